"""What a user asks of a bag: its topics and counts, the episodes in it, and whether anything was lost.

    python -m aope_sim_node.recording.inspect_bag DIR [--json out.json] [--salvage]

JSON: {"path", "files", "topics": {topic: count}, "lost_messages": n,
       "episodes": [{"run", "episode", "seed", "makespan_s", "decisions": {"FR": n, ...}, "complete",
                     "problems", "policies": {"FR": [...], ...}, "policy_ranges": {"FR": [{"policy", "fallback",
                     "first_tick", "last_tick", "decisions", "waited_ticks"}, ...], ...}, "duplicate_answers",
                     "fallbacks"}],
 "damage": [...]}
`lost_messages` counts what the simulator sent or received (its episode end messages say so) but the bag lacks;
an episode is complete when every one of its messages is in the bag (bag_episodes); `decisions` are the applied
decisions recorded per agent; `policies` the policy ids whose answers were applied; `policy_ranges` per agent the
runs of consecutive decisions answered by one policy, the agent's own (`fallback` none) or the simulator's fallback
(with its reason), with the ticks of their first and last decision (a scheduled or live swap, a fallback) and the
ticks those decisions waited for their answers while sim time ran on (decision_applied.applied_frame − frame; 0 in
lockstep; printed as ", waited S s" where not 0);
`fallbacks` the episode end's count of fallback decisions per agent and reason; `complete`: no message lost
and every episode complete, as the recorder's own check (recorder.recording_incomplete) counts it.

Exit codes: 0 the bag is complete, 1 it lacks messages or holds an incomplete episode (or a damaged file read with
--salvage), 2 it cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from aope_interfaces_py import codec
from aope_interfaces_py.agents import tick_to_s
from aope_interfaces_py.cli import check_output_file, silence_closed_stdout
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.bag_episodes import BagEpisodes, read_episodes

__all__ = ["bag_report", "main"]


def bag_report(bag: BagEpisodes) -> dict[str, Any]:
    episodes = []
    for record in bag.episodes:
        episodes.append({
            "run": record.uid[0],
            "episode": record.uid[1],
            "seed": record.seed,
            "makespan_s": record.end.makespan_s if record.end is not None else None,
            "decisions": record.decisions,
            "complete": record.complete,
            "problems": list(record.problems),
            "policies": record.policies(),
            "policy_ranges": record.policy_ranges(),
            "duplicate_answers": record.end.duplicates if record.end is not None else None,
            "fallbacks": record.end.fallbacks if record.end is not None else None,
        })
    lost = bag.lost_messages()
    return {
        "path": str(bag.path),
        "files": [str(f.path) for f in bag.files],
        "topics": dict(bag.topic_counts),
        "lost_messages": lost,
        "episodes": episodes,
        "damage": list(bag.damage),
        "complete": not lost and not bag.damage and all(record.complete for record in bag.episodes),
    }


def _print(report: dict[str, Any]) -> None:
    incomplete = sum(not episode["complete"] for episode in report["episodes"])
    print(f"bag {report['path']}: {len(report['files'])} file(s), {sum(report['topics'].values())} messages, "
          f"{report['lost_messages']} lost, {incomplete} of {len(report['episodes'])} episodes incomplete: "
          + ("complete" if report["complete"] else "INCOMPLETE"))
    for topic, count in report["topics"].items():
        print(f"  {count:8d}  {topic}")
    for episode in report["episodes"]:
        state = "complete" if episode["complete"] else "INCOMPLETE: " + "; ".join(episode["problems"])
        makespan = "-" if episode["makespan_s"] is None else f"{episode['makespan_s']:.1f} s"
        policies = ", ".join(f"{agent} {'/'.join(ids) or '-'}" for agent, ids in episode["policies"].items())
        print(f"  run {episode['run']} episode {episode['episode']} seed {episode['seed']}: makespan {makespan}, "
              f"{sum(episode['decisions'].values())} decisions ({policies}), duplicates "
              f"{episode['duplicate_answers']}, {state}")
        for agent, runs in episode["policy_ranges"].items():
            if runs:
                print(f"    {agent}: " + ", ".join(_policy_run(run) for run in runs))
    for damage in report["damage"]:
        print(f"  damaged: {damage}")


def _policy_run(run: dict[str, Any]) -> str:
    """'P7 ticks 4-1093 (60)', or for the simulator's fallback 'fallback F3 (deadline) ticks ...'."""
    who = run["policy"] if run["fallback"] == codec.FALLBACK_NONE else f"fallback {run['policy']} ({run['fallback']})"
    waited = f", waited {tick_to_s(run['waited_ticks']):g} s" if run["waited_ticks"] else ""  # sim time ran on
    return f"{who} ticks {run['first_tick']}-{run['last_tick']} ({run['decisions']}{waited})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="inspect_bag.sh", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", help="bag directory (or one .mcap file)")
    parser.add_argument("--json", default=None, help="also write the report as JSON to this file")
    parser.add_argument("--salvage", action="store_true",
                        help="read a damaged file record by record up to the damage instead of failing")
    args = parser.parse_args(argv)
    try:
        check_output_file("--json", args.json)
        report = bag_report(read_episodes(Path(args.bag), salvage=args.salvage))
    except (BagError, codec.CodecError, ValueError) as error:
        print(f"inspect_bag: {error}", file=sys.stderr)
        return 2
    if args.json:  # before printing: a reader that closes the pipe early (| head) must not cost the file
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    try:
        _print(report)
    except BrokenPipeError:
        silence_closed_stdout()
    return 0 if report["complete"] else 1


if __name__ == "__main__":
    sys.exit(main())

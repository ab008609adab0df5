"""Sweep the §17 rule combinations: screen all of them on a few seeds, re-evaluate the best on fresh seeds.

    python -m aope_trainer.rule_sweep --orders LM --json aope_trainer/results/rule_sweep_LM.json

Protocol (AOPE_SPEC.md §17): all 8⁴ = 4096 combinations F<i>-P<j>-R<k>-S<l> on the screening seeds 1..8; the 40
with the lowest screening mean makespan re-evaluated on seeds 10001..10192; the best is the lowest mean there.
PR1 rules use the head-item reading (distance = 82 − x_head). The results file is written atomically as the sweep
goes and a run with the same file resumes where the last one stopped (it refuses a file made with other options).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from aope_agents.errors import PolicyError
from aope_agents.rules import RULE_LETTERS, RULES_PER_AGENT, parse_rule
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.api import EpisodeEnd, SimError
from aope_sim_node.orders import OrderDataError, OrderSet
from aope_trainer.evaluate import format_table, makespan_summary
from aope_trainer.headless import (
    Task,
    add_orders_arguments,
    add_parallel_arguments,
    code_revision,
    command_line,
    orders_from_args,
    run_in_pool,
    seed_range,
    write_json_atomic,
)

__all__ = ["SweepError", "combinations", "main", "sweep"]

RESULT_KIND = "rule_sweep"
RESULT_FORMAT = 1
PR1_READING = "head-item: count = head-type run length R(c), distance = 82 - x_head(c)"
_SAVE_INTERVAL_S = 2.0


class SweepError(ValueError):
    """A results file that cannot be resumed with the given options (names the file and the field)."""


def combinations(rule_sets: Sequence[Sequence[int]]) -> list[str]:
    """Names 'F<i>-P<j>-R<k>-S<l>' of the product of the per-agent rule indices, FR varying slowest."""
    return ["-".join(f"{RULE_LETTERS[agent]}{index}" for agent, index in zip(AgentId, combo, strict=True))
            for combo in itertools.product(*rule_sets)]


def parse_rule_sets(text: str | None) -> list[list[int]]:
    """'F3,F1,P7,R4,R5,S2' → the rule indices per agent (agents not named keep all 8); None → all rules."""
    rule_sets: list[list[int]] = [[] for _ in AgentId]
    for name in (text.split(",") if text else []):
        rule = parse_rule(name.strip())
        if rule is None:
            raise ValueError(f"--rules: {name.strip()!r} is not a rule name (F0..F7, P0..P7, R0..R7, S0..S7)")
        if rule[1] not in rule_sets[rule[0]]:
            rule_sets[rule[0]].append(rule[1])
    return [sorted(indices) or list(range(RULES_PER_AGENT)) for indices in rule_sets]


def _settings(orders: OrderSet, screen_seeds: list[int], final_seeds: list[int], top_n: int,
              rule_sets: list[list[int]]) -> dict[str, Any]:
    """The fields a resumed run must share with the file it resumes."""
    return {
        "kind": RESULT_KIND,
        "format": RESULT_FORMAT,
        "orders": orders.name,
        "orders_id": orders.id(),
        "t_ofs": orders.t_ofs,
        "pr1_reading": PR1_READING,
        "screen_seeds": {"first": screen_seeds[0], "count": len(screen_seeds)},
        "final_seeds": {"first": final_seeds[0], "count": len(final_seeds)},
        "top_n": top_n,
        "rules": {name: [f"{RULE_LETTERS[agent]}{i}" for i in rule_sets[agent]]
                  for agent, name in zip(AgentId, AGENT_NAMES, strict=True)},
    }


def _load_previous(path: Path, settings: dict[str, Any]) -> dict[str, Any]:
    if not path.exists():
        return {"screening": {}, "final": {}}
    try:
        previous = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise SweepError(f"{path}: cannot resume from it: {error}") from None
    for field, value in settings.items():
        if previous.get(field) != value:
            raise SweepError(f"{path}: cannot resume: field {field!r} is {previous.get(field)!r} in the file but"
                             f" {value!r} for this run (use another --json, or the same options)")
    return {"screening": dict(previous.get("screening", {})), "final": dict(previous.get("final", {}))}


class _Sweep:
    """The results so far, saved atomically at most every _SAVE_INTERVAL_S and at every stage's end."""

    def __init__(self, path: Path | None, header: dict[str, Any], previous: dict[str, Any]) -> None:
        self.path = path
        self.header = header
        self.screening: dict[str, float] = previous["screening"]
        self.final: dict[str, dict[str, float]] = previous["final"]
        self.summary: dict[str, Any] = {}
        self._saved_at = time.monotonic()

    def save(self, force: bool = False) -> None:
        if self.path is None or (not force and time.monotonic() - self._saved_at < _SAVE_INTERVAL_S):
            return
        # sorted by name, so that the file does not depend on the order in which workers finished
        write_json_atomic(self.path, {**self.header, **self.summary, "screening": dict(sorted(self.screening.items())),
                                      "final": dict(sorted(self.final.items()))})
        self._saved_at = time.monotonic()


def _run_stage(orders: OrderSet, names: list[str], seeds: list[int], jobs: int, progress: bool, description: str,
               on_done: Callable[[str, list[EpisodeEnd]], None]) -> None:
    tasks = [Task(name, tuple(seeds)) for name in names]
    for index, ends in run_in_pool(orders, tasks, jobs, description, progress):
        on_done(names[index], ends)


def sweep(orders: OrderSet, screen_seeds: list[int], final_seeds: list[int], top_n: int, rule_sets: list[list[int]],
          jobs: int, results_path: Path | None, command: str, progress: bool = True) -> dict[str, Any]:
    settings = _settings(orders, screen_seeds, final_seeds, top_n, rule_sets)
    previous = _load_previous(results_path, settings) if results_path is not None else {"screening": {}, "final": {}}
    state = _Sweep(results_path, {**settings, "command": command, "code_revision": code_revision()}, previous)
    names = combinations(rule_sets)
    order = {name: index for index, name in enumerate(names)}

    def screened(name: str, ends: list[EpisodeEnd]) -> None:
        state.screening[name] = makespan_summary(ends)["mean_s"]
        state.save()

    _run_stage(orders, [n for n in names if n not in state.screening], screen_seeds, jobs, progress,
               f"screen {len(names)} combinations", screened)
    state.save(force=True)

    top = sorted(names, key=lambda name: (state.screening[name], order[name]))[:top_n]

    def evaluated(name: str, ends: list[EpisodeEnd]) -> None:
        state.final[name] = {**makespan_summary(ends), "screen_mean_s": state.screening[name]}
        state.save()

    _run_stage(orders, [n for n in top if n not in state.final], final_seeds, jobs, progress,
               f"re-evaluate top {len(top)}", evaluated)
    ranked = sorted(top, key=lambda name: (state.final[name]["mean_s"], order[name]))
    best = ranked[0]
    state.summary = {
        "best": {"name": best, "rules": dict(zip(AGENT_NAMES, best.split("-"), strict=True)), **state.final[best]},
        "best_mean_s": state.final[best]["mean_s"],
        "best_std_s": state.final[best]["std_s"],
        "top": [{"name": name, **state.final[name]} for name in ranked],
    }
    state.save(force=True)
    return {**state.header, **state.summary}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rule_sweep", description=__doc__.split("\n\n")[0])
    add_orders_arguments(parser)
    parser.add_argument("--json", default=None, help="results file: written as the sweep goes, resumed if present")
    parser.add_argument("--screen-seed", type=int, default=1, help="first screening seed (default 1)")
    parser.add_argument("--screen-episodes", type=int, default=8, help="screening episodes per combination (8)")
    parser.add_argument("--final-seed", type=int, default=10001, help="first re-evaluation seed (default 10001)")
    parser.add_argument("--final-episodes", type=int, default=192, help="re-evaluation episodes (default 192)")
    parser.add_argument("--top", type=int, default=40, help="combinations re-evaluated (default 40)")
    parser.add_argument("--rules", default=None,
                        help="restrict the rules, e.g. F1,F3,P7,R4,S2 (agents not named keep all 8)")
    add_parallel_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    try:
        if args.top < 1:
            raise ValueError(f"--top must be >= 1, got {args.top}")
        orders = orders_from_args(args)
        result = sweep(orders, seed_range(args.screen_seed, args.screen_episodes),
                       seed_range(args.final_seed, args.final_episodes), args.top, parse_rule_sets(args.rules),
                       args.jobs, Path(args.json) if args.json else None,
                       command_line("aope_trainer.rule_sweep", argv), progress=not args.no_progress)
    except (OrderDataError, PolicyError, SimError, ValueError) as error:
        print(f"rule_sweep: {error}", file=sys.stderr)
        return 2
    final = result["final_seeds"]
    print(f"orders {orders.name}: best of {len(result['top'])} re-evaluated on seeds {final['first']}.."
          f"{final['first'] + final['count'] - 1} (screening mean in the last column)")
    rows = [(entry["name"], final["count"], entry) for entry in result["top"][:10]]
    table = format_table(rows).split("\n")
    print("\n".join(f"{line}  {'screen_s' if i == 0 else format(rows[i - 1][2]['screen_mean_s'], '9.1f')}"
                    for i, line in enumerate(table)))
    print(f"best {result['best']['name']}: {result['best_mean_s']:.1f} ± {result['best_std_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""bench_pairs: did a change slow anything down? Runs the benchmarks of two revisions alternately in one sitting and
compares the medians of each figure (issue 18: within 5 % of the figure before the change).

    scripts/bench_pairs.sh --old cb4a81c --pairs 5 --json /tmp/pairs.json

`--old` and `--new` are each a checkout directory or a git revision (a revision is checked out into a temporary
worktree of this repository, set up with its own venv and build, and removed at the end); `--new` defaults to
this checkout. Pair i runs old then new when i is even and new then old when it is odd, so a drift of the
machine's speed over the sitting falls on both sides alike. Each bench runs with its own quick arguments (below)
through the checkout's own scripts/, so each side runs its own code; both read the order data this checkout reads.
Only the benchmarks' figures are compared, each as new / old of the medians (a figure where more is better is
inverted, so a ratio above 1 is always a slowdown). Pause every training run first: the figures are only as good
as the machine is quiet.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from aope_interfaces_py.cli import command_main, option
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.provenance import REPO_ROOT, check_results_file, provenance
from aope_sim_node.sim.orders import default_order_dir

Figures = dict[str, float]


@dataclass(frozen=True)
class Bench:
    """One benchmark as the pairs run it: its script, its quick arguments and the figures read from its JSON."""

    script: str
    args: tuple[str, ...]
    figures: Callable[[Any], Figures]
    """the JSON → {figure: value}; a name ending in '_per_s' is a rate (more is better)"""


def _sim_figures(rows: list[dict[str, Any]]) -> Figures:
    return {f"{row['orders']} {row['policy']} {row['path']} ms_per_episode": row["ms_per_episode"] for row in rows}


def _ros_figures(figures: dict[str, Any]) -> Figures:
    return {name: figures[name] for name in ("p50_ms", "p99_ms", "LM_s_per_episode", "HM_s_per_episode")}


def _mcap_figures(figures: dict[str, Any]) -> Figures:
    return {name: figures[name] for name in ("write_transitions_per_s", "read_transitions_per_s",
                                             "ros_s_per_episode_with_recorder",
                                             "ros_s_per_episode_with_recorder_standalone")}


def _train_figures(rows: list[dict[str, Any]]) -> Figures:
    return {f"{row['framework']} {row['orders']} {name}": row[name] for row in rows
            for name in ("iteration_s", "collect_s", "write_s", "read_s", "update_s")}


BENCHES: dict[str, Bench] = {
    # 40 episodes a timed run: at bench_sim's 10 a run lasts ~0.1 CPU s and the VM's noise moved medians ±30–55 %
    "bench_sim": Bench("bench_sim.sh", ("--episodes", "40", "--repeats", "5"), _sim_figures),
    # its episodes an order set come from --ros-episodes
    "bench_ros": Bench("bench_ros.sh", ("--launches", "2"), _ros_figures),
    "bench_mcap": Bench("bench_mcap.sh", ("--overhead-episodes", "10", "--overhead-rounds", "3", "--loss-episodes",
                                          "10"), _mcap_figures),
    "bench_train": Bench("bench_train.sh", ("--frameworks", "cdsc", "--orders", "LM", "--iterations", "3"),
                         _train_figures),
}


@dataclass(frozen=True, kw_only=True)
class BenchPairsConfig:
    old: str = option(help="the code before the change: a checkout directory or a git revision")
    new: str = option(str(REPO_ROOT), help="the code after it: a checkout directory or a git revision")
    benches: str = option(",".join(BENCHES), help="comma-separated benchmarks")
    pairs: int = option(5, help="old/new pairs per benchmark (the medians are compared)")
    ros_episodes: int = option(20, help="bench_ros's episodes an order set (at 6 the per-episode medians moved ±10 %% "
                                        "from one run to the next, at 20 the runs of one revision still spread over "
                                        "±15 %%)")
    tolerance_pct: float = option(5.0, help="the slowdown of a figure that fails the comparison, in percent")
    json: str | None = option(None, help="write every run's figures and the comparison to this JSON file")

    def __post_init__(self) -> None:
        unknown = sorted(set(self.benches.split(",")) - set(BENCHES))
        if unknown:
            raise ValueError(f"--benches: unknown {', '.join(unknown)} (known: {', '.join(BENCHES)})")
        if self.pairs < 1:
            raise ValueError(f"--pairs must be >= 1, got {self.pairs}")
        if self.ros_episodes < 1:
            raise ValueError(f"--ros-episodes must be >= 1, got {self.ros_episodes}")

    def bench(self, name: str) -> Bench:
        """A benchmark with the arguments of this sitting."""
        bench = BENCHES[name]
        if name == "bench_ros":
            return replace(bench, args=(*bench.args, "--episodes", str(self.ros_episodes)))
        return bench
        check_results_file("--json", self.json)


def _checkout(spec: str, flag: str, scratch: Path) -> Path:
    """The checkout directory of `spec`: itself if it is one, else a new worktree at that revision, set up."""
    path = Path(spec)
    if (path / "scripts" / "setup.sh").is_file():
        return path.resolve()
    revision = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{spec}^{{commit}}"], cwd=REPO_ROOT,
                              capture_output=True, text=True)
    if revision.returncode != 0:
        raise ValueError(f"{flag} {spec}: neither a checkout directory (with scripts/setup.sh) nor a git revision")
    worktree = scratch / flag.lstrip("-")
    subprocess.run(["git", "worktree", "add", "--detach", str(worktree), revision.stdout.strip()], cwd=REPO_ROOT,
                   check=True, capture_output=True)
    print(f"bench_pairs: {flag} {spec} checked out in {worktree}; setting it up", flush=True)
    subprocess.run(["bash", str(worktree / "scripts" / "setup.sh")], check=True)
    return worktree


def run_once(checkout: Path, bench: Bench, out: Path, retries: list[dict[str, Any]]) -> Figures:
    """One run's figures; a failed run is run once more (a deployment that failed to start, say), and noted in
    `retries`: a second failure ends the sitting."""
    environment = {**os.environ, "AOPE_ORDER_DIR": str(default_order_dir().resolve())}
    for attempt in range(2):
        done = subprocess.run(["bash", str(checkout / "scripts" / bench.script), *bench.args, "--json", str(out)],
                              cwd=checkout, env=environment, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
        if done.returncode == 0:
            return bench.figures(json.loads(out.read_text()))
        failure = f"{checkout}/scripts/{bench.script} failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}"
        if attempt == 0:
            retries.append({"checkout": str(checkout), "bench": bench.script, "failure": failure})
            print(f"bench_pairs: {failure.splitlines()[0]}; running it once more", flush=True)
    raise RuntimeError(failure)


def _slowdown(name: str, old: float, new: float) -> float:
    """new / old, inverted for a rate: above 1 is slower either way."""
    return old / new if name.endswith("_per_s") else new / old


def compare(runs: dict[str, list[Figures]], tolerance_pct: float) -> list[dict[str, Any]]:
    """One row per figure: the medians of the old and the new runs, the slowdown and whether it is within the
    tolerance."""
    rows = []
    for name in runs["old"][0]:
        old = statistics.median(run[name] for run in runs["old"])
        new = statistics.median(run[name] for run in runs["new"])
        slowdown = _slowdown(name, old, new)
        rows.append({"figure": name, "old_median": old, "new_median": new, "slowdown": slowdown,
                     "within_tolerance": slowdown <= 1 + tolerance_pct / 100})
    return rows


def _run(config: BenchPairsConfig, argv: list[str]) -> int:
    made_by = provenance("aope_trainer.bench.bench_pairs", argv)
    report: dict[str, Any] = {"config": asdict(config), "load_average_start": os.getloadavg(), "benches": {},
                              "retries": []}
    with tempfile.TemporaryDirectory(prefix="bench_pairs_") as scratch_dir:
        scratch = Path(scratch_dir)
        checkouts = {"old": _checkout(config.old, "--old", scratch), "new": _checkout(config.new, "--new", scratch)}
        report["checkouts"] = {side: str(path) for side, path in checkouts.items()}
        try:
            for name in config.benches.split(","):
                bench, runs = config.bench(name), {"old": [], "new": []}
                for pair in range(config.pairs):
                    for side in ("old", "new") if pair % 2 == 0 else ("new", "old"):
                        runs[side].append(run_once(checkouts[side], bench, scratch / f"{name}_{side}_{pair}.json",
                                                    report["retries"]))
                        print(f"bench_pairs: {name} pair {pair + 1}/{config.pairs} {side} done", flush=True)
                rows = compare(runs, config.tolerance_pct)
                report["benches"][name] = {"runs": runs, "comparison": rows}
                for row in rows:
                    print(f"{name:<11} {row['figure']:<52} old {row['old_median']:12.4f} new {row['new_median']:12.4f}"
                          f" {100 * (row['slowdown'] - 1):+6.1f} %{'' if row['within_tolerance'] else '  SLOWER'}",
                          flush=True)
                if config.json:  # after each benchmark: a later one's failure keeps the finished ones
                    write_json_atomic(config.json, {**report, **made_by})
        finally:
            for checkout in checkouts.values():
                if checkout.is_relative_to(scratch):
                    subprocess.run(["git", "worktree", "remove", "--force", str(checkout)], cwd=REPO_ROOT,
                                   check=False, capture_output=True)
    report["load_average_end"] = os.getloadavg()
    if config.json:
        write_json_atomic(config.json, {**report, **made_by})
    slower = [row for bench in report["benches"].values() for row in bench["comparison"]
              if not row["within_tolerance"]]
    return 1 if slower else 0


main = command_main(BenchPairsConfig, "bench_pairs.sh", __doc__, _run, errors=(ValueError,))


if __name__ == "__main__":
    raise SystemExit(main())

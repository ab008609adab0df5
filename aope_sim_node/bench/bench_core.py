"""Where the time of an episode goes in the compiled core: run by hand, not a test.

    python -m aope_sim_node.bench.bench_core [--orders LM,HM] [--episodes 64] [--repeats 5] [--json out.json]

Rows per order set (CPU time of this process, pinned to one core, median of the repeats, ms per episode):
  built-in            run_episodes(random:0) entirely in C++, idle stretches skipped in closed form
  built-in-ticking    the same with skip_idle_ticks=False (one tick at a time)
  sim-step            the actions of a random:0 episode replayed through Sim.step only (C++ + one binding call)
  sim-step-mask       the same plus Sim.mask() at each decision
  python-random       Sim + aope_sim_node.sim.counter_rng.choose_valid called from Python at each decision
  vecsim-step         VecSim with all episodes in lockstep, first valid action (numpy argmax), step time only
  vecsim-random       VecSim plus counter_rng.choose_valid_batch per agent at each lockstep step
aope_trainer.bench.bench_sim measures the public Simulator / VecSimulator paths on top of this.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

from aope_sim_node.sim.counter_rng import choose_valid, choose_valid_batch
from aope_sim_node.sim.compiled import Sim, VecSim, run_episodes
from aope_sim_node.sim.orders import load_orders

__all__ = ["main"]


def _median_ms(run: Callable[[np.ndarray], None], seeds: np.ndarray, repeats: int) -> float:
    """Median CPU ms per episode of run(seeds) over `repeats` runs, after one warm-up run."""
    run(seeds)
    per_episode = []
    for _ in range(repeats):
        start = time.process_time()
        run(seeds)
        per_episode.append(1000 * (time.process_time() - start) / seeds.size)
    return statistics.median(per_episode)


def _python_random(sim: Sim, seed: int, record: list[int] | None = None) -> None:
    sim.reset(seed)
    done = False
    while not done:
        action = choose_valid(sim.mask(), seed, sim.agent, sim.k)[0]
        if record is not None:
            record.append(action)
        done = sim.step(action)


def _vec_run(vec: VecSim, seeds: np.ndarray, batched_random: bool) -> None:
    vec.reset(seeds)
    actions = np.zeros(seeds.size, np.int64)
    while not vec.all_done:
        if batched_random:
            for agent in range(4):
                rows = np.flatnonzero(vec.agent == agent)
                if rows.size:
                    actions[rows] = choose_valid_batch(vec.masks[rows], vec.seeds[rows], agent, vec.k[rows])[0]
        else:
            actions[:] = vec.masks.argmax(axis=1)
        vec.step(actions)


def _rows(spec: str, episodes: int, repeats: int) -> list[dict[str, object]]:
    orders = load_orders(spec)
    args = orders.backend_args()
    seeds = np.arange(1, episodes + 1, dtype=np.int64)
    sim = Sim(*args)
    replays = {int(seed): [] for seed in seeds}
    for seed, actions in replays.items():
        _python_random(sim, seed, actions)

    def replay(with_mask: bool) -> Callable[[np.ndarray], None]:
        def run(batch: np.ndarray) -> None:
            for seed in batch.tolist():
                sim.reset(seed)
                for action in replays[seed]:
                    if with_mask:
                        sim.mask()
                    sim.step(action)
        return run

    vec = VecSim(*args, episodes)
    cases: dict[str, Callable[[np.ndarray], None]] = {
        "built-in": lambda batch: run_episodes(*args, batch, "random:0"),
        "built-in-ticking": lambda batch: run_episodes(*args, batch, "random:0", skip_idle_ticks=False),
        "sim-step": replay(with_mask=False),
        "sim-step-mask": replay(with_mask=True),
        "python-random": lambda batch: [_python_random(sim, seed) for seed in batch.tolist()],
        "vecsim-step": lambda batch: _vec_run(vec, batch, batched_random=False),
        "vecsim-random": lambda batch: _vec_run(vec, batch, batched_random=True),
    }
    decisions = sum(len(actions) for actions in replays.values()) / episodes
    return [{"orders": orders.name, "path": path, "ms_per_episode": _median_ms(run, seeds, repeats),
             "decisions_per_episode": decisions} for path, run in cases.items()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_core", description=__doc__.split("\n\n")[0])
    parser.add_argument("--orders", default="LM,HM", help="comma-separated order specs (default LM,HM)")
    parser.add_argument("--episodes", type=int, default=64, help="episodes per timed run (default 64)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs; the median is reported (default 5)")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.episodes < 1 or args.repeats < 1:
        print(f"bench_core: --episodes and --repeats must be >= 1, got {args.episodes}, {args.repeats}",
              file=sys.stderr)
        return 2
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    rows = []
    for spec in args.orders.split(","):
        for row in _rows(spec.strip(), args.episodes, args.repeats):
            print(f"{row['orders']:<4} {row['path']:<18} {row['ms_per_episode']:8.3f} ms/episode", flush=True)
            rows.append(row)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as stream:
            json.dump(rows, stream, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

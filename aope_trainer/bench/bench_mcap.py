"""bench_mcap.sh: the recording figures of issue 4.

    bench_mcap.sh [--json out.json] [--overhead-episodes 30] [--overhead-rounds 7] [--loss-episodes 100]

  record_overhead_pct        ROS episode wall time with the recorder vs without (same seeds, policy and orders),
                             from the simulator node's per-episode wall_s (first request to end), for launch.sh
                             --record (the recorder in the simulator's process, aope_sim_node.recording.composed): the median
                             over rounds of each round's overhead against the round's run without a recorder (a
                             round runs the settings one after another, every other round in reverse order, so the
                             runs of a pair are close in time and a steady drift of the machine's speed favours no
                             setting; one disturbed run moves the median less than a mean);
                             record_overhead_rounds_pct lists them, and record_overhead_mean_pct is the ratio of the
                             mean wall times over all rounds;
                             record_overhead_standalone_pct (and _rounds_pct, _mean_pct): the same for the recorder
                             as a process of its own
  write_transitions_per_s    headless bag writing: 64 LM episodes held in memory (~40k decisions) → one .mcap file
  read_transitions_per_s     reading that bag (from the file, in a fresh process) into training transitions
  flush_cpu_ms_per_episode   what the recorder's crash safety costs: process CPU per episode of writing the LM
                             episodes one by one with BagFileWriter.flush() (pool drained, file flushed and synced)
                             after each, as the recorder does before an episode is reported, minus the same writes
                             without it (alternating, medians of --repeats each); flush_wall_ms the flush's own
                             median wall time (on the recorder's thread, not the simulator's)
  lost_messages_100_episodes messages the simulator published but the recording lacks, over 100 recorded episodes

Each run of the ROS deployment is scripts/launch.sh's (aope_agents.deploy.launch: simulator node, four agent nodes,
optionally the recorder) on a ROS_DOMAIN_ID of its own (claimed with a lock file), with loopback discovery.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.policies.registry import resolve
from aope_interfaces_py.domain import claim_domain_id
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.rosbag2_metadata import write_bag_metadata
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.sim.contract import episode_seeds
from aope_sim_node.sim.simulator import VecSimulator
from aope_agents.deploy.launch import LaunchConfig
from aope_agents.deploy.launch import run as launch
from aope_interfaces_py.cli import option, parse_config
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.files import write_json_atomic
from aope_trainer.data.collector import EpisodeBagWriter, simulate_batch

__all__ = ["BenchConfig", "RosRun", "main", "run_ros_episodes"]



@dataclass(frozen=True)
class RosRun:
    """What one deployment run gave."""

    exit_code: int
    """scripts/launch.sh's exit code: 0 when every node (the recorder included) ended cleanly"""
    episodes: list[dict[str, Any]]
    """the simulator node's results lines (seed, makespan_s, wall_s, ...)"""
    log_dir: Path


def run_ros_episodes(orders: str, policy: str, seed: int, episodes: int, work_dir: Path,
                     record: Path | None = None, run_id: int = 0, recorder: str = "composed") -> RosRun:
    """Run the deployment of scripts/launch.sh (and the recorder into `record`) for `episodes` episodes, on a
    ROS_DOMAIN_ID of its own; run_id 0 is also the headless collector's default, so the episode uids compare."""
    run_dir = work_dir / "logs"
    config = LaunchConfig(orders=orders, policy=policy, seed=seed, episodes=episodes, run_dir=str(run_dir),
                          record=None if record is None else str(record), recorder=recorder, run_id=run_id,
                          quiet=True)
    with claim_domain_id() as domain_id, _environment(ROS_DOMAIN_ID=str(domain_id)):
        code = launch(config, [])
    results = run_dir / "results.jsonl"
    lines = results.read_text().splitlines() if results.exists() else []
    return RosRun(exit_code=code, episodes=[json.loads(line) for line in lines], log_dir=run_dir)


@contextmanager
def _environment(**values: str) -> Iterator[None]:
    """Set environment variables for the block (the launcher's processes inherit them)."""
    previous = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in previous.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _write_bag(directory: Path, batch: Any, orders: Any) -> float:
    start = time.perf_counter()
    with BagFileWriter(directory / f"{directory.name}_0.mcap") as writer:
        out = EpisodeBagWriter(writer, orders, Topics(""), 0, "cpp")
        out.write_policy_infos(batch.policy)
        out.write_batch(batch)
    write_bag_metadata(directory, [writer.info()])
    return time.perf_counter() - start


_READ_SCRIPT = """
import sys, time
start = time.perf_counter()
from aope_trainer.data.dataset import read_dataset
imported = time.perf_counter()
data = read_dataset(sys.argv[1])
print(data.n_transitions, time.perf_counter() - imported)
"""


def _read_in_fresh_process(directory: Path) -> tuple[int, float]:
    """(transitions, seconds) of read_dataset in a new interpreter: nothing of the bag is in memory yet."""
    output = subprocess.run([sys.executable, "-c", _READ_SCRIPT, str(directory)], capture_output=True, text=True,
                            check=True).stdout.split()
    return int(output[0]), float(output[1])


@dataclass(frozen=True)
class BenchConfig:
    """bench_mcap.sh: recording overhead, headless write/read throughput and losses over many recorded episodes."""

    json: str | None = option(None, help="write the figures to this JSON file")
    orders: str = option("LM", help="order set")
    policy: str = option("F3-P7-R4-S2", help="policy of the ROS runs (a rule combination)")
    seed: int = option(1, help="first seed")
    overhead_episodes: int = option(30, help="ROS episodes per overhead run")
    overhead_rounds: int = option(7, help="overhead runs without and with the recorder, alternating (the "
                                  "machine's speed drifts: more rounds give a steadier median)")
    loss_episodes: int = option(100, help="recorded ROS episodes checked for losses")
    throughput_episodes: int = option(64, help="episodes of the headless bag")
    repeats: int = option(3, help="headless write/read repetitions (the best is reported)")

    def __post_init__(self) -> None:
        for name in ("overhead_episodes", "overhead_rounds", "loss_episodes", "throughput_episodes", "repeats"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        # every run starts at --seed: the longest one reaches furthest
        episode_seeds(self.seed, max(self.overhead_episodes, self.loss_episodes, self.throughput_episodes))
        check_results_file("--json", self.json)


def _headless_figures(config: BenchConfig, work: Path) -> dict[str, float]:
    from aope_sim_node.sim.orders import load_orders

    orders = load_orders(config.orders)
    seeds = list(episode_seeds(config.seed, config.throughput_episodes))
    batch = simulate_batch(VecSimulator(orders, len(seeds)), resolve("random:0", orders), seeds, 0)
    writes, reads = [], []
    for repeat in range(config.repeats):
        directory = work / f"headless{repeat}"
        directory.mkdir()
        writes.append(_write_bag(directory, batch, orders))
        n, seconds = _read_in_fresh_process(directory)
        if n != batch.n_decisions:
            raise RuntimeError(f"{directory}: read {n} transitions, wrote {batch.n_decisions}")
        reads.append(seconds)
    size = sum(p.stat().st_size for p in (work / "headless0").glob("*.mcap"))
    return {"transitions": batch.n_decisions, "bag_mb": size / 1e6,
            "write_transitions_per_s": batch.n_decisions / min(writes),
            "read_transitions_per_s": batch.n_decisions / min(reads)}


def _flush_figures(config: BenchConfig, work: Path) -> dict[str, float]:
    from aope_sim_node.sim.orders import load_orders

    orders = load_orders(config.orders)
    policy = resolve(config.policy, orders)
    simulator = VecSimulator(orders, 1)
    batches = [simulate_batch(simulator, policy, [seed], episode)
               for episode, seed in enumerate(episode_seeds(config.seed, config.throughput_episodes))]
    cpu: dict[bool, list[float]] = {True: [], False: []}
    flush_walls = []
    for repeat in range(2 * config.repeats):
        flushing = repeat % 2 == 0
        started = time.process_time()
        with BagFileWriter(work / f"flush{repeat}.mcap", fsync=True) as writer:
            out = EpisodeBagWriter(writer, orders, Topics(""), 0, simulator.backend)
            out.write_policy_infos(policy)
            for batch in batches:
                out.write_batch(batch)
                if flushing:
                    flush_started = time.perf_counter()
                    writer.flush()
                    flush_walls.append(time.perf_counter() - flush_started)
        cpu[flushing].append(time.process_time() - started)
    added = (float(np.median(cpu[True])) - float(np.median(cpu[False]))) / len(batches)
    return {"flush_cpu_ms_per_episode": 1e3 * added, "flush_wall_ms": 1e3 * float(np.median(flush_walls))}


_OVERHEAD_SETTINGS = ("plain", "composed", "standalone")
"""No recorder; launch.sh --record's default recorder, in the simulator's process; the recorder as a process."""


def _mean_wall(run: RosRun, what: str) -> float:
    if run.exit_code != 0 or not run.episodes:
        raise RuntimeError(f"{what}: launch exit {run.exit_code}, {len(run.episodes)} episodes (logs {run.log_dir})")
    return float(np.mean([episode["wall_s"] for episode in run.episodes]))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        config = parse_config(BenchConfig, argv, "bench_mcap.sh", "Recording overhead, bag throughput, losses.")
    except ValueError as error:
        print(f"bench_mcap: {error}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="aope-bench-mcap-") as temporary:
        work = Path(temporary)
        figures: dict[str, Any] = _headless_figures(config, work)
        print(f"headless: {figures['transitions']} transitions, {figures['bag_mb']:.1f} MB, write "
              f"{figures['write_transitions_per_s']:.0f}/s, read {figures['read_transitions_per_s']:.0f}/s", flush=True)
        figures.update(_flush_figures(config, work))
        print(f"flush after each episode: {figures['flush_cpu_ms_per_episode']:+.2f} ms of CPU per episode, the flush "
              f"{figures['flush_wall_ms']:.2f} ms of wall time (median)", flush=True)
        # alternate the settings, so that a change of the machine's load hits all alike
        walls: dict[str, list[float]] = {setting: [] for setting in _OVERHEAD_SETTINGS}
        for round_index in range(config.overhead_rounds):
            # every other round in reverse order: a steady drift of the machine's speed then favours no setting
            order = _OVERHEAD_SETTINGS if round_index % 2 == 0 else _OVERHEAD_SETTINGS[::-1]
            for setting in order:
                name = f"{setting}{round_index}"
                run = run_ros_episodes(config.orders, config.policy, config.seed, config.overhead_episodes,
                                       work / name, record=None if setting == "plain" else work / f"{name}_bag",
                                       recorder="composed" if setting == "plain" else setting)
                walls[setting].append(_mean_wall(run, name))
        without = float(np.mean(walls["plain"]))
        figures["ros_s_per_episode_without_recorder"] = without
        for setting, suffix in (("composed", ""), ("standalone", "_standalone")):
            with_recorder = float(np.mean(walls[setting]))
            figures[f"ros_s_per_episode_with_recorder{suffix}"] = with_recorder
            rounds = [100.0 * (w / p - 1.0) for w, p in zip(walls[setting], walls["plain"])]
            figures[f"record_overhead{suffix}_rounds_pct"] = rounds
            figures[f"record_overhead{suffix}_mean_pct"] = 100.0 * (with_recorder / without - 1.0)
            overhead = figures[f"record_overhead{suffix}_pct"] = float(np.median(rounds))
            print(f"ROS: {without:.3f} s/episode without the recorder, {with_recorder:.3f} s with the {setting} one: "
                  f"{overhead:+.1f} % (median of the rounds {', '.join(f'{r:+.1f}' for r in rounds)}; of the means "
                  f"{figures[f'record_overhead{suffix}_mean_pct']:+.1f} %)", flush=True)
        figures["ros_s_per_episode_runs"] = walls
        loss_run = run_ros_episodes(config.orders, config.policy, config.seed, config.loss_episodes, work / "loss",
                                    record=work / "loss_bag")
        bag = read_episodes(work / "loss_bag")
        complete = sum(record.complete for record in bag.episodes)
        figures["lost_messages_100_episodes"] = bag.lost_messages()
        figures["loss_episodes_recorded_complete"] = complete
        figures["launch_exit"] = loss_run.exit_code
        print(f"losses: {figures['lost_messages_100_episodes']} messages over {config.loss_episodes} recorded "
              f"episodes ({complete} complete), launch exit {loss_run.exit_code}", flush=True)
    figures["config"] = asdict(config)
    figures.update(provenance("aope_trainer.bench.bench_mcap", argv))
    if config.json:
        write_json_atomic(config.json, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())

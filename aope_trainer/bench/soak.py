"""soak.sh: one deployment run for many episodes, every node's memory sampled as it goes (issue 22).

    soak.sh --episodes N [--policy SPEC] [--orders LM] [--record DIR [--recorder composed|standalone]]
            [--serve [--bag-per-request]] [--every K] [--warmup 500] [--json F] [--png F] [--tracemalloc E1,E2]

Without --serve it runs scripts/launch.sh's deployment (aope_agents.deploy.launch: the simulator and four agent
nodes forked by its fork server, the standalone recorder with --recorder standalone) for N episodes; with --serve
a serving deployment (aope_agents.deploy.serving, as `train.sh --collect ros` drives it) that gets requests of K
episodes on run_episodes, each after the agents' policy was set again (as each iteration does), with one bag per
request under the work directory with --bag-per-request (each finished bag but the last is deleted, as
train.sh keeps only the last: 10,000 LM episodes would be ~2 GB).

Every node is found by its PID (the fork server's children, named aope-<node>) and its resident set size read from
/proc/PID/status (VmRSS) every K episodes, counted from the simulator's results file (one line per ended
episode; launch's side channel). Output: per node the samples (episodes, RSS MB), the RSS at the first and last
sample, and `growth_mb_per_1000`: the slope of a least-squares line through the samples after --warmup episodes,
per 1,000 episodes (`growth_mb` that slope times the episodes after the warm-up); a PNG of RSS against episodes.

--tracemalloc E1,E2,...: every node traces its Python allocations (aope_interfaces_py.memtrace) and dumps a snapshot
at those episode counts; the JSON then lists per node the allocation sites that grew most between the first and
the last snapshot (tracemalloc's compare_to, by traceback). Tracing slows the nodes: its RSS figures are not the
soak's.

Ctrl-C or SIGTERM stops the deployment and reports the samples taken so far (exit 130). The run uses a
ROS_DOMAIN_ID of its own (claimed with a lock file) and loopback discovery.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tracemalloc
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.deploy.forkserver import process_name
from aope_agents.deploy.serving import ServingDeployment
from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.cli import check_output_directory, check_output_file, command_main, exit_now, option
from aope_interfaces_py.domain import claim_domain_id
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.memtrace import ENV as TRACEMALLOC_ENV
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.topics import RECORDER_NODE, SIM_NODE, agent_node_name
from aope_sim_node.sim.contract import episode_seeds
from aope_sim_node.sim.orders import OrdersConfig

__all__ = ["SoakConfig", "linear_growth", "main", "node_pids", "rss_mb"]

RUNS_DIR = Path(__file__).resolve().parents[2] / "runs" / "soak"
_POLL_S = 0.2
_FIND_NODES_S = 120.0
"""the longest the nodes may take to appear (forked once the launcher imported the policy)"""
_TOP_SITES = 8
"""allocation sites listed per node from a tracemalloc diff"""
_INTERRUPTED = 130
"""exit code after Ctrl-C or SIGTERM: the deployment is stopped and the samples so far are reported"""


@dataclass(frozen=True)
class SoakConfig(OrdersConfig):
    """Options of scripts/soak.sh."""

    episodes: int = option(2000, help="episodes to run")
    policy: str = option("F3-P7-R4-S2", help="policy spec of the agents (aope_agents.policies.registry)")
    seed: int = option(1, help="first seed (seeds seed .. seed+episodes-1)")
    record: str | None = option(None, help="record into this new bag directory (not with --serve: see "
                                           "--bag-per-request)")
    recorder: str = option("composed", help="with --record: composed (in the simulator's process) or standalone")
    serve: bool = option(False, help="drive a serving deployment with run_episodes requests of --every episodes")
    bag_per_request: bool = option(False, help="with --serve: record one bag per request (the last one kept)")
    every: int = option(50, help="sample every node's RSS every so many episodes (with --serve: the episodes per "
                                 "request)")
    warmup: int = option(500, help="episodes left out of the growth fit")
    json: str | None = option(None, help="write the samples and figures to this JSON file")
    png: str | None = option(None, help="draw RSS against episodes per node into this PNG file")
    run_dir: str | None = option(None, help="work directory: logs, request bags, snapshots (default "
                                            "<repository>/runs/soak/<date>)")
    tracemalloc: str | None = option(None, help="episode counts E1,E2,... at which each node dumps a tracemalloc "
                                                "snapshot; the JSON lists what grew between the first and the last")

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        episode_seeds(self.seed, self.episodes)
        if self.every < 1:
            raise ValueError(f"--every must be >= 1, got {self.every}")
        if self.warmup < 0:
            raise ValueError(f"--warmup must be >= 0, got {self.warmup}")
        if self.serve and self.record:
            raise ValueError("--record is not for --serve: --bag-per-request records one bag per request")
        if self.bag_per_request and not self.serve:
            raise ValueError("--bag-per-request needs --serve")
        if self.recorder not in ("composed", "standalone"):
            raise ValueError(f"--recorder must be composed or standalone, got {self.recorder!r}")
        check_output_directory("--record", self.record, new=True)
        check_output_directory("--run-dir", self.run_dir)
        check_results_file("--json", self.json)
        check_output_file("--png", self.png)
        self.snapshot_counts()

    def snapshot_counts(self) -> list[int]:
        if self.tracemalloc is None:
            return []
        try:
            counts = sorted({int(count) for count in self.tracemalloc.split(",")})
        except ValueError:
            counts = []
        if len(counts) < 2 or counts[0] < 0 or counts[-1] > self.episodes:
            raise ValueError(f"--tracemalloc takes two or more episode counts within 0..--episodes, got "
                             f"{self.tracemalloc!r}")
        return counts


def rss_mb(pid: int) -> float | None:
    """Resident set size of process `pid` in MB (10⁶ bytes), None once it has ended."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024 / 1e6
    return None


def _children(pid: int) -> list[int]:
    children = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat[stat.rfind(")") + 2 :].split()[1]) == pid:
                children.append(int(entry.name))
    return children


def node_pids(launch_pid: int, names: list[str]) -> dict[str, int]:
    """The PIDs of the nodes `names` a launch supervisor started: the children of its fork server, by their process
    names (forkserver.process_name)."""
    wanted = {process_name(name)[:15]: name for name in names}
    found: dict[str, int] = {}
    for server in _children(launch_pid):
        for pid in _children(server):
            try:
                comm = Path(f"/proc/{pid}/comm").read_text().strip()
            except OSError:
                continue
            if comm in wanted:
                found[wanted[comm]] = pid
    return found


def linear_growth(episodes: list[int], rss: list[float], warmup: int) -> dict[str, float | int | None]:
    """The least-squares slope of RSS against episodes after `warmup`, per 1,000 episodes, and what it comes to
    over those episodes; None with fewer than two samples after the warm-up."""
    x = np.asarray(episodes, float)
    y = np.asarray(rss, float)
    after = x >= warmup
    if after.sum() < 2 or np.ptp(x[after]) == 0:
        return {"growth_mb_per_1000": None, "growth_mb": None, "fit_samples": int(after.sum())}
    slope = float(np.polyfit(x[after], y[after], 1)[0])
    return {"growth_mb_per_1000": slope * 1000, "growth_mb": slope * float(np.ptp(x[after])),
            "fit_samples": int(after.sum())}


class _Samples:
    """RSS samples of every node, by episode count."""

    def __init__(self, pids: dict[str, int]) -> None:
        self.pids = pids
        self.episodes: list[int] = []
        self.rss: dict[str, list[float | None]] = {name: [] for name in pids}
        self.started_s = time.monotonic()
        self.wall_s: list[float] = []

    def take(self, episodes: int) -> None:
        if self.episodes and self.episodes[-1] == episodes:
            return
        self.episodes.append(episodes)
        self.wall_s.append(time.monotonic() - self.started_s)
        for name, pid in self.pids.items():
            self.rss[name].append(rss_mb(pid))


def _ended_episodes(results: Path) -> int:
    try:
        with results.open("rb") as stream:
            return stream.read().count(b"\n")
    except FileNotFoundError:
        return 0


def _node_names(config: SoakConfig) -> list[str]:
    standalone = (config.record is not None or config.bag_per_request) and config.recorder == "standalone"
    return [SIM_NODE, *(agent_node_name(agent) for agent in AgentId)] + ([RECORDER_NODE] if standalone else [])


def _wait_for_nodes(launch: subprocess.Popen[bytes] | None, launch_pid: int, names: list[str]) -> dict[str, int]:
    deadline = time.monotonic() + _FIND_NODES_S
    while True:
        pids = node_pids(launch_pid, names)
        if len(pids) == len(names):
            return pids
        if (launch is not None and launch.poll() is not None) or time.monotonic() > deadline:
            raise RuntimeError(f"soak: the deployment's nodes {sorted(set(names) - set(pids))} did not appear")
        time.sleep(_POLL_S)


def _soak_launch(config: SoakConfig, work: Path) -> tuple[_Samples, int]:
    """launch.sh's deployment for config.episodes episodes, sampled every config.every ended episodes."""
    logs = work / "logs"
    command = [sys.executable, "-m", "aope_agents.deploy.launch", "--orders", config.orders, "--policy",
               config.policy, "--seed", str(config.seed), "--episodes", str(config.episodes), "--quiet",
               "--run-dir", str(logs)]
    if config.locations is not None:
        command += ["--locations", config.locations]
    if config.record is not None:
        command += ["--record", config.record, "--recorder", config.recorder]
    with (work / "launch.log").open("wb") as log:
        launch = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        samples = _Samples(_wait_for_nodes(launch, launch.pid, _node_names(config)))
        results = logs / "results.jsonl"
        sampled = -config.every
        try:
            while launch.poll() is None:
                ended = _ended_episodes(results)
                if ended >= sampled + config.every and ended < config.episodes:
                    samples.take(ended)
                    sampled = ended
                time.sleep(_POLL_S)
        except KeyboardInterrupt:
            return samples, _INTERRUPTED
        return samples, launch.returncode
    finally:
        if launch.poll() is None:
            launch.terminate()
            launch.wait()


def _soak_serve(config: SoakConfig, work: Path) -> tuple[_Samples, int]:
    """A serving deployment sent requests of config.every episodes, the policy set again before each."""
    policy = resolve(config.policy, config.load_orders())
    with ServingDeployment(work, config.orders, config.locations, record=config.bag_per_request) as deployment:
        deployment.use_policy(config.policy, policy)
        assert deployment.launch_pid is not None
        samples = _Samples(_wait_for_nodes(None, deployment.launch_pid, _node_names(config)))
        seeds = episode_seeds(config.seed, config.episodes)
        previous_bag: str | None = None
        try:
            for request_id, start in enumerate(range(0, config.episodes, config.every)):
                samples.take(start)
                if request_id:
                    deployment.use_policy(config.policy, policy)  # as each training iteration sets its checkpoint
                done = deployment.run(request_id, seeds[start : start + config.every]).done
                if previous_bag is not None:
                    shutil.rmtree(previous_bag)
                previous_bag = done.bag if config.bag_per_request else None
        except KeyboardInterrupt:
            return samples, _INTERRUPTED
        return samples, 0


def _tracemalloc_diffs(snapshots: Path, counts: list[int]) -> dict[str, Any]:
    """Per node, the allocation sites that grew most between its first and its last snapshot."""
    diffs: dict[str, Any] = {}
    for first in sorted(snapshots.glob(f"*-ep{counts[0]}.snapshot")):
        node_pid = first.name[: -len(f"-ep{counts[0]}.snapshot")]
        last = snapshots / f"{node_pid}-ep{counts[-1]}.snapshot"
        if not last.exists():
            continue
        before, after = tracemalloc.Snapshot.load(str(first)), tracemalloc.Snapshot.load(str(last))
        stats = after.compare_to(before, "traceback")
        diffs[node_pid] = {
            "episodes": [counts[0], counts[-1]],
            "total_growth_kb": sum(stat.size_diff for stat in stats) / 1e3,
            "top": [{"size_diff_kb": stat.size_diff / 1e3, "count_diff": stat.count_diff,
                     "traceback": [f"{frame.filename}:{frame.lineno}" for frame in stat.traceback]}
                    for stat in stats[:_TOP_SITES]],
        }
    return diffs


def _figures(config: SoakConfig, samples: _Samples) -> dict[str, Any]:
    nodes = {}
    for name, pid in samples.pids.items():
        points = [(e, r) for e, r in zip(samples.episodes, samples.rss[name]) if r is not None]
        episodes, rss = [e for e, _ in points], [r for _, r in points]
        nodes[name] = {"pid": pid, "episodes": episodes, "rss_mb": rss,
                       "rss_first_mb": rss[0] if rss else None, "rss_last_mb": rss[-1] if rss else None,
                       "rss_max_mb": max(rss) if rss else None, **linear_growth(episodes, rss, config.warmup)}
    return nodes


def _draw(path: str, config: SoakConfig, nodes: dict[str, Any], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(9, 5))
    for name, node in nodes.items():
        growth = node["growth_mb_per_1000"]
        label = f"{name} ({'n/a' if growth is None else f'{growth:+.2f}'} MB / 1000 episodes)"
        axes.plot(node["episodes"], node["rss_mb"], marker=".", label=label)
    axes.axvline(config.warmup, color="grey", linestyle=":", label=f"warm-up ({config.warmup})")
    axes.set_xlabel("episodes ended")
    axes.set_ylabel("RSS (MB)")
    axes.set_title(title, fontsize=9)
    axes.legend(fontsize=8)
    axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _stop(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)  # the deployment is stopped on the way out


def run(config: SoakConfig, argv: list[str]) -> int:
    signal.signal(signal.SIGTERM, _stop)
    made_by = provenance("aope_trainer.bench.soak", argv)  # the code that runs, even if the tree changes meanwhile
    work = Path(config.run_dir or RUNS_DIR / time.strftime("%Y%m%d-%H%M%S"))
    work.mkdir(parents=True, exist_ok=True)
    counts = config.snapshot_counts()
    snapshots = work / "tracemalloc"
    if counts:
        os.environ[TRACEMALLOC_ENV] = f"{snapshots}:{','.join(map(str, counts))}"
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    load_before = os.getloadavg()
    started_s = time.monotonic()
    with claim_domain_id() as domain_id:
        os.environ["ROS_DOMAIN_ID"] = str(domain_id)
        samples, code = (_soak_serve if config.serve else _soak_launch)(config, work)
    wall_s = time.monotonic() - started_s
    nodes = _figures(config, samples)
    mode = ("serve" + (", bag per request" if config.bag_per_request else "") if config.serve else "launch") + (
        f", record ({config.recorder})" if config.record else "")
    title = f"{config.episodes} episodes, {config.policy}, {config.orders}, {mode}; wall {wall_s / 60:.1f} min"
    for name, node in nodes.items():
        growth = node["growth_mb_per_1000"]
        print(f"{name:6s} pid {node['pid']:7d}  RSS {node['rss_first_mb']:7.1f} -> {node['rss_last_mb']:7.1f} MB"
              f"  growth after {config.warmup}: " + ("n/a" if growth is None else
                                                      f"{growth:+.3f} MB / 1000 episodes ({node['growth_mb']:+.2f} MB)"))
    diffs = _tracemalloc_diffs(snapshots, counts) if counts else {}
    for node_pid, diff in diffs.items():
        print(f"tracemalloc {node_pid}: {diff['total_growth_kb']:+.1f} kB between episodes {diff['episodes']}")
        for site in diff["top"][:4]:
            print(f"  {site['size_diff_kb']:+9.1f} kB {site['count_diff']:+7d} blocks  "
                  + " <- ".join(reversed(site["traceback"][-3:])))
    print(f"soak: {len(samples.episodes)} samples, wall {wall_s:.0f} s, exit {code}, load average "
          f"{load_before[0]:.1f} -> {os.getloadavg()[0]:.1f}; work directory {work}")
    if config.png:
        _draw(config.png, config, nodes, title)
    if config.json:
        write_json_atomic(config.json, {
            **made_by, "config": asdict(config), "mode": mode,
            "wall_s": wall_s, "exit_code": code, "load_average_before": load_before,
            "load_average_after": os.getloadavg(), "work_dir": str(work), "nodes": nodes, "tracemalloc": diffs})
    return code


main = command_main(SoakConfig, "soak.sh", __doc__, run)


if __name__ == "__main__":
    exit_now(main())

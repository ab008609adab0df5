"""The fault study: what SIGKILLed and stalled controllers cost a deployment that falls back and respawns (issue 20
item 5), as the swap study measures what swaps cost.

    scripts/fault_study.sh --orders LM --policy cdsc --episodes 32 --seed 10001 --faults kill:2 \
        --real-time-factor 100 --json faults_LM.json --png faults_LM.png

It runs the seeds S..S+N-1 twice on a paced, recorded launch.sh deployment with --respawn and --fallback best: a
no-fault control, then the faulted run. An episodic launch (--episodes N), not a serving one: its episodes follow
each other in one bag and one summary, and the results file of its run directory says when each episode ends, so
that nothing needs to be requested or waited for. In each episode of the faulted run the study injects the faults
of --faults at seeded random sim times, each to a random agent (seeded: --seed): `kill:R` R SIGKILLs,
`stall:MS[:R]` R SIGSTOPs (default 1), each followed by SIGCONT after MS wall milliseconds. Faults go only to the
agent processes of the launch the study started itself, by PID (the fork server's children, by process name; a
respawned agent has a new PID, looked up again for each fault). A fault's sim time is drawn in [0.1, 0.9] of the
seed's headless makespan, reached when the deployment's /clock (the study subscribes to it) says so; the sim time
it lands at is the fault's `sim_s` (freezes for pending decisions make it later in wall time than planned).

It reports, per run: the episodes completed; the fallback decisions per agent; the restarts; the messages lost in
the bag (goal 0); and the makespan change of the faulted run against headless evaluate.sh on the same seeds, with
Welch's t-test (the control's too). Per fault, the decision of the faulted agent that the fault first held up (its
first with a request tick after the fault's) and:
- from the bag: its request tick, the tick the simulator applied its answer at (`applied_tick`:
  decision_applied.applied_frame; sim time runs on while an answer is late under --fallback in a paced run), the
  sim seconds the unit waited between them (`sim_wait_s`) before the fallback or the returning agent answered, the
  fallback decisions of the agent from then on until it answered itself again (`fallback_decisions`, `reasons`) and
  the sim seconds from the fault to the tick that answer was applied at (`returned_after_s`);
- from what the study saw go by (its nodes subscribe to the requests, the applied decisions and /clock; the bag
  holds no wall time), by the times the simulator sent them (their DDS source timestamps, so that the study's own
  lag in taking them does not shorten a wait): the wall seconds between the decision's first request and its
  applied decision (`wall_wait_s`, about sim_wait_s / the real-time factor) and the wall seconds from the fault to
  the agent's own answer (`returned_after_wall_s`).

The JSON holds orders, orders_id, policy, faults_spec, real_time_factor, seeds, `headless` (makespans_s), `control`
and `faulted` (each: episodes_completed, makespans_s, mean_s, the comparison with headless — change_pct,
change_pct_ci95, welch_t, welch_df, p_value —, fallbacks per agent, restarts, left_to_fallback, lost_messages, wall_s,
bag, summary), `faults` (one row per injected fault: episode, seed, kind, agent, planned_sim_s, stall_ms, pid,
injected, sim_s, request_tick, applied_tick, sim_wait_s, wall_wait_s, fallback_decisions, reasons,
returned_after_s, returned_after_wall_s), config, command and code_revision. The PNG shows each run's makespan change
with its interval and the per-fault waits.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.deploy.forkserver import launched_nodes, process_name
from aope_agents.deploy.launch import RUNS_DIR
from aope_agents.deploy.shm import mapped_ports, remove_unused_ports
from aope_agents.policies.errors import PolicyError
from aope_agents.policies.registry import resolve
from aope_agents.rollout.headless import seed_range
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.cli import check_output_file, command_main, option
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.topics import Topics, agent_node_name
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.bag_reader import read_bag
from aope_sim_node.sim.contract import SimError
from aope_sim_node.sim.orders import OrderDataError, OrdersConfig
from aope_trainer.evaluation.evaluate import evaluate
from aope_trainer.evaluation.swap_study import welch_comparison

__all__ = ["FaultStudyConfig", "main", "parse_faults"]

KILL, STALL = "kill", "stall"
_FAULT_WINDOW = (0.1, 0.9)
"""A fault's sim time, as a share of the seed's headless makespan."""
_TICKS_PER_S = 10
_POLL_S = 0.01
_HEAD = codec.head_columns(codec.DecisionRequestMsg)
"""episode, agent and k sit in the same columns of a request and of an applied decision"""


def parse_faults(spec: str) -> list[tuple[str, int]]:
    """--faults kill:R,stall:MS[:R] as the faults of one episode: (kind, stall ms or 0), in drawing order."""
    faults: list[tuple[str, int]] = []
    for part in filter(None, (part.strip() for part in spec.split(","))):
        kind, _, rest = part.partition(":")
        try:
            numbers = [int(n) for n in rest.split(":")]
        except ValueError:
            numbers = []
        if kind == KILL and len(numbers) == 1 and numbers[0] >= 0:
            faults += [(KILL, 0)] * numbers[0]
        elif kind == STALL and len(numbers) in (1, 2) and numbers[0] > 0 and min(numbers) >= 0:
            faults += [(STALL, numbers[0])] * (numbers[1] if len(numbers) == 2 else 1)
        else:
            raise ValueError(f"--faults: {part!r} is neither kill:R nor stall:MS[:R] (R >= 0 faults per episode, "
                             f"MS > 0 wall milliseconds)")
    return faults


@dataclass(frozen=True, kw_only=True)
class FaultStudyConfig(OrdersConfig):
    policy: str = option("cdsc", help="the policy of the agents (launch.sh --policy)")
    episodes: int = option(32, help="episodes per run N: seeds S..S+N-1")
    seed: int = option(10001, help="first episode seed S; also seeds the faults' draw")
    faults: str = option("kill:2", help="the faults of each episode: kill:R (R SIGKILLs), stall:MS[:R] (R SIGSTOPs, "
                                        "default 1, each continued after MS wall ms), comma-separated")
    real_time_factor: float = option(100.0, help="the deployment's pacing (sim seconds per wall second)")
    decision_deadline_ms: float = option(200.0, help="launch.sh --decision-deadline-ms")
    run_dir: str | None = option(None, help="where the two launches keep their logs, bags and summaries (default "
                                            "<repository>/runs/ros/fault-study-<date>)")
    json: str | None = option(None, help="write the results to this JSON file")
    png: str | None = option(None, help="write the makespan changes and the per-fault waits as a PNG")

    def __post_init__(self) -> None:
        seed_range(self.seed, self.episodes)
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if not parse_faults(self.faults):
            raise ValueError(f"--faults names no fault: {self.faults!r}")
        if self.real_time_factor <= 0:
            raise ValueError(f"--real-time-factor must be > 0 (faults land at sim times of a paced run), got "
                             f"{self.real_time_factor}")
        check_results_file("--json", self.json)
        check_output_file("--png", self.png)

    @property
    def seeds(self) -> list[int]:
        return seed_range(self.seed, self.episodes)


@dataclass
class _Fault:
    episode: int
    seed: int
    kind: str
    agent: str
    planned_sim_s: float
    stall_ms: int
    pid: int | None = None
    injected: bool = False
    sim_s: float | None = None
    """the sim time it was injected at (its episode's /clock)"""
    injected_s: float | None = field(default=None, repr=False)
    """the wall (system clock) time it was injected at, as the decisions' source timestamps"""


@dataclass
class _Launch:
    """One launch.sh run of the study and the faults it gets."""

    name: str
    directory: Path
    faults: list[_Fault] = field(default_factory=list)

    @property
    def bag(self) -> Path:
        return self.directory / "bag"

    @property
    def summary(self) -> Path:
        return self.directory / "summary.json"


def _draw_faults(config: FaultStudyConfig, headless_s: list[float]) -> list[_Fault]:
    draw = random.Random(config.seed)
    faults = []
    for episode, (seed, makespan_s) in enumerate(zip(config.seeds, headless_s, strict=True)):
        for kind, stall_ms in parse_faults(config.faults):
            at_s = makespan_s * draw.uniform(*_FAULT_WINDOW)
            faults.append(_Fault(episode, seed, kind, draw.choice(AGENT_NAMES), round(at_s, 1), stall_ms))
    return sorted(faults, key=lambda fault: (fault.episode, fault.planned_sim_s))


def _agent_pid(launcher_pid: int, agent: str) -> int | None:
    """The PID of the launch's agent node (a respawned one has a new PID): by its process name, among the fork
    server's children."""
    comm = process_name(agent_node_name(AgentId[agent]))
    for pid in launched_nodes(launcher_pid):
        try:
            if Path(f"/proc/{pid}/comm").read_text().strip() == comm:
                return pid
        except OSError:
            continue
    return None


_Key = tuple[int, int, int]
"""(episode, agent, k) of a decision"""


class _Observer:
    """The deployment as it runs, seen by the study's own rclpy nodes: its sim time (/clock), with the episode it
    belongs to (a new episode's clock starts again below the last tick), and, per decision, the wall time
    (system clock) at which the simulator sent its first request and its applied decision (the bag holds no wall
    time). The clock has a node and a thread of its own, so that the decisions' traffic does not hold it back."""

    def __init__(self) -> None:
        import threading

        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rosgraph_msgs.msg import Clock

        from aope_interfaces_py.qos import CLOCK_QOS, DECISION_QOS, EPISODE_QOS

        self.tick, self.episode = -1, 0
        self.requested: dict[_Key, float] = {}
        self.applied: dict[_Key, float] = {}
        self._context = Context()
        rclpy.init(context=self._context)
        array_type = codec.message_types()[0]
        topics = Topics("")
        clock = rclpy.create_node("fault_study_clock", context=self._context)
        clock.create_subscription(Clock, topics.clock, self._on_clock, CLOCK_QOS)
        decisions = rclpy.create_node("fault_study_decisions", context=self._context)
        for agent in AgentId:
            decisions.create_subscription(array_type, topics.request(agent),
                                          lambda message, info: self._on_decision(message, info, self.requested),
                                          DECISION_QOS)
        decisions.create_subscription(array_type, topics.applied,
                                      lambda message, info: self._on_decision(message, info, self.applied),
                                      EPISODE_QOS)
        self._spinning = []
        for node in (clock, decisions):
            executor = SingleThreadedExecutor(context=self._context)
            executor.add_node(node)
            thread = threading.Thread(target=executor.spin, daemon=True)
            thread.start()
            self._spinning.append((node, executor, thread))

    def _on_clock(self, message: Any) -> None:
        tick = message.clock.sec * _TICKS_PER_S + message.clock.nanosec // (1_000_000_000 // _TICKS_PER_S)
        if tick < self.tick:
            self.episode += 1
        self.tick = tick

    @staticmethod
    def _on_decision(message: Any, info: Mapping[str, Any], seen: dict[_Key, float]) -> None:
        data = message.data
        key = (int(data[_HEAD["episode"]]), int(data[_HEAD["agent"]]), int(data[_HEAD["k"]]))
        seen.setdefault(key, info["source_timestamp"] / 1e9)  # a re-sent request counts from its first send

    def close(self) -> None:
        import rclpy

        for node, executor, thread in self._spinning:
            executor.shutdown()
            node.destroy_node()
            thread.join(5)
        rclpy.try_shutdown(context=self._context)
        self._context.destroy()  # the participant (and its shared-memory port) now, not at exit


@dataclass
class _Observed:
    """What the study saw go by in a run, per decision (episode, agent, k): the wall (system clock) time the
    simulator sent its first request and its applied decision at."""

    requested: dict[_Key, float]
    applied: dict[_Key, float]


def _run_launch(config: FaultStudyConfig, run: _Launch) -> tuple[float, _Observed]:
    """Run one launch with its faults injected: its wall seconds and what the study saw go by."""
    run.directory.mkdir(parents=True, exist_ok=True)
    kills = sum(fault.kind == KILL for fault in run.faults)
    command = [sys.executable, "-m", "aope_agents.deploy.launch", "--orders", config.orders, "--policy",
               config.policy, "--seed", str(config.seed), "--episodes", str(config.episodes),
               "--real-time-factor", str(config.real_time_factor), "--fallback", "best",
               "--decision-deadline-ms", str(config.decision_deadline_ms), "--respawn", str(max(kills, 1)),
               "--record", str(run.bag), "--summary", str(run.summary), "--run-dir", str(run.directory / "logs"),
               "--quiet"]
    if config.locations:
        command += ["--locations", config.locations]
    observer = _Observer()  # discovered while the launch starts
    started_s = time.monotonic()
    with (run.directory / "launch.out").open("wb") as output:
        launcher = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT)
        try:
            _inject(run, launcher, observer)
            code = launcher.wait()
        finally:
            if launcher.poll() is None:
                launcher.send_signal(signal.SIGINT)  # launch stops its nodes
                launcher.wait(60)
            # the ports of the deployment's killed nodes, which launch left as this observer still mapped them
            ports = mapped_ports(os.getpid())
            observer.close()
            remove_unused_ports(ports)
    if code != 0:
        raise RuntimeError(f"fault study: the {run.name} launch exited with code {code} (see "
                           f"{run.directory / 'launch.out'})")
    return time.monotonic() - started_s, _Observed(observer.requested, observer.applied)


def _inject(run: _Launch, launcher: subprocess.Popen[bytes], observer: _Observer) -> None:
    """Follow the launch's sim time (its /clock) and inject each fault once its episode reaches the fault's sim
    time; the sim time it was injected at is the fault's."""
    pending = list(run.faults)
    stalled: list[tuple[float, int]] = []  # (when to continue, pid)
    try:
        while launcher.poll() is None:
            now = time.monotonic()
            for due_s, pid in [item for item in stalled if item[0] <= now]:
                stalled.remove((due_s, pid))
                _signal(pid, signal.SIGCONT)
            episode, tick = observer.episode, observer.tick
            while pending and (pending[0].episode < episode or (pending[0].episode == episode and tick >= round(
                    pending[0].planned_sim_s * _TICKS_PER_S))):
                fault = pending.pop(0)
                if fault.episode < episode:
                    continue  # its episode ended first (a short one): not injected
                fault.pid = _agent_pid(launcher.pid, fault.agent)
                if fault.pid is None or any(pid == fault.pid for _, pid in stalled):
                    continue  # the agent waits for its restart, or is stopped already
                fault.injected = _signal(fault.pid, signal.SIGKILL if fault.kind == KILL else signal.SIGSTOP)
                fault.sim_s, fault.injected_s = tick / _TICKS_PER_S, time.time()
                if fault.injected and fault.kind == STALL:
                    stalled.append((now + fault.stall_ms / 1e3, fault.pid))
            time.sleep(_POLL_S)
    finally:
        for _, pid in stalled:
            _signal(pid, signal.SIGCONT)


def _signal(pid: int, signum: signal.Signals) -> bool:
    try:
        os.kill(pid, signum)
    except ProcessLookupError:
        return False
    return True


def _applied_rows(bag: Path) -> dict[tuple[int, int], list[tuple[int, int, int, str]]]:
    """Per (episode, agent): (k, request tick, the tick it was applied at, fallback reason) of each applied decision,
    by k."""
    from rclpy.serialization import deserialize_message

    array_type = codec.message_types()[0]
    rows: dict[tuple[int, int], list[tuple[int, int, int, str]]] = {}
    for file in read_bag(bag):
        for _, payload in file.messages(Topics("").applied):
            message = codec.decode(deserialize_message(payload, array_type), codec.DecisionAppliedMsg)
            rows.setdefault((message.episode, int(message.agent)), []).append(
                (message.k, message.frame, message.applied_frame, message.fallback))
    return {key: sorted(value) for key, value in rows.items()}


def _fault_reading(fault: _Fault, rows: list[tuple[int, int, int, str]], observed: _Observed) -> dict[str, Any]:
    """One fault's cost: from the bag, the first of the agent's decisions after the fault's sim time and the
    fallbacks from then on until the agent answered itself again; from what the study saw go by, the wall time that
    decision waited and the wall time until the agent's own answer."""
    fault_tick = round((fault.sim_s or 0.0) * _TICKS_PER_S)
    after = [row for row in rows if row[1] > fault_tick]  # one at the fault's tick may have been answered before it
    if not after:
        return {"request_tick": None}
    first = after[0]
    fallbacks = []
    returned = None
    for row in after:
        if row[3] == codec.FALLBACK_NONE:
            returned = row
            break
        fallbacks.append(row[3])
    agent = int(AgentId[fault.agent])
    requested = observed.requested.get((fault.episode, agent, first[0]))
    applied = observed.applied.get((fault.episode, agent, first[0]))
    seen = requested is not None and applied is not None
    own = None if returned is None else observed.applied.get((fault.episode, agent, returned[0]))
    return {"request_tick": first[1], "applied_tick": first[2], "sim_wait_s": (first[2] - first[1]) / _TICKS_PER_S,
            "wall_wait_s": round(applied - requested, 4) if seen else None,  # type: ignore[operator]
            "fallback_decisions": len(fallbacks), "reasons": {r: fallbacks.count(r) for r in sorted(set(fallbacks))},
            "returned_after_s": None if returned is None else (returned[2] - fault_tick) / _TICKS_PER_S,
            "returned_after_wall_s": None if own is None or fault.injected_s is None else round(
                own - fault.injected_s, 4)}


def _report(run: _Launch, headless: np.ndarray, wall_s: float) -> dict[str, Any]:
    import json

    summary = json.loads(run.summary.read_text())
    recorded = read_episodes(run.bag)
    makespans = np.array([episode["t_end"] / _TICKS_PER_S for episode in summary["episodes"]])
    fallbacks: dict[str, int] = dict.fromkeys(AGENT_NAMES, 0)
    for key, n in summary["ros"]["fallbacks"].items():
        fallbacks[key.split(".")[0]] += n
    comparison = welch_comparison(headless, makespans) if len(makespans) == len(headless) else {}
    return {"episodes_completed": sum(episode.complete for episode in recorded.episodes),
            "makespans_s": makespans.tolist(), "mean_s": float(makespans.mean()), **comparison,
            "fallbacks": fallbacks, "restarts": len(summary["restarts"]),
            "left_to_fallback": len(summary["left_to_fallback"]), "lost_messages": recorded.lost_messages(),
            "wall_s": round(wall_s, 3), "bag": str(run.bag), "summary": str(run.summary)}


def _plot(result: dict[str, Any], out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only: no display here
    from matplotlib import pyplot as plt

    figure, (changes, waits) = plt.subplots(1, 2, figsize=(10, 4.2))
    runs = [name for name in ("control", "faulted") if "change_pct" in result[name]]
    values = [result[name]["change_pct"] for name in runs]
    errors = np.array([[v - result[n]["change_pct_ci95"][0], result[n]["change_pct_ci95"][1] - v]
                       if result[n].get("change_pct_ci95") else [0.0, 0.0] for n, v in zip(runs, values)]).T
    changes.bar(runs, values, yerr=errors if len(runs) else None, capsize=4, color=["tab:gray", "tab:red"][:len(runs)])
    changes.axhline(0.0, color="black", linewidth=0.8)
    changes.set_ylabel("makespan change against headless (%)")
    changes.set_title(f"fallbacks: control {sum(result['control']['fallbacks'].values())}, "
                      f"faulted {sum(result['faulted']['fallbacks'].values())}")
    measured = [row for row in result["faults"] if row.get("request_tick") is not None]
    for kind, colour in ((KILL, "tab:red"), (STALL, "tab:orange")):
        rows = [row for row in measured if row["kind"] == kind]
        rows = [row for row in rows if row["returned_after_wall_s"] is not None]
        if not rows:
            continue
        waits.scatter([row["sim_s"] for row in rows], [row["returned_after_wall_s"] for row in rows], label=kind,
                      color=colour, s=14)
    waits.set_xlabel("fault's sim time in its episode (s)")
    waits.set_ylabel("wall s until the agent answered itself again")
    waits.legend()
    episodes = len(result["headless"]["makespans_s"])
    figure.suptitle(f"{result['orders']}: {result['policy']}, faults {result['faults_spec']}, {episodes} episodes, "
                    f"real-time factor {result['real_time_factor']:g}")
    figure.tight_layout()
    figure.savefig(out, dpi=120)
    plt.close(figure)


def _run(config: FaultStudyConfig, argv: list[str]) -> int:
    orders = config.load_orders()
    resolve(config.policy, orders)  # the policy exists and fits before anything runs
    seeds = config.seeds
    print(f"orders {orders.name} (sha256 {orders.sha256[:12]}), seeds {seeds[0]}..{seeds[-1]}, policy {config.policy},"
          f" faults {config.faults}, real-time factor {config.real_time_factor:g}", flush=True)
    headless = np.array([end.makespan_s for end in evaluate(orders, config.policy, seeds, 1, progress=False)])
    directory = Path(config.run_dir or RUNS_DIR / f"fault-study-{time.strftime('%Y%m%d-%H%M%S')}")
    control = _Launch("control", directory / "control")
    faulted = _Launch("faulted", directory / "faulted", _draw_faults(config, headless.tolist()))
    reports = {}
    observed = _Observed({}, {})
    for run in (control, faulted):
        wall_s, observed = _run_launch(config, run)  # what the faulted run showed is kept
        reports[run.name] = _report(run, headless, wall_s)
        print(f"{run.name}: {reports[run.name]['episodes_completed']}/{len(seeds)} episodes completed, change "
              f"{reports[run.name].get('change_pct', float('nan')):+.2f} %, fallbacks {reports[run.name]['fallbacks']}"
              f", restarts {reports[run.name]['restarts']}, lost {reports[run.name]['lost_messages']}, wall "
              f"{wall_s:.1f} s", flush=True)
    applied = _applied_rows(faulted.bag)
    rows = [{key: value for key, value in asdict(fault).items() if key != "injected_s"} | _fault_reading(
        fault, applied.get((fault.episode, int(AgentId[fault.agent])), []), observed)
        for fault in faulted.faults if fault.injected]
    result = {"orders": orders.name, "orders_id": orders.id(), "policy": config.policy, "faults_spec": config.faults,
              "real_time_factor": config.real_time_factor, "seeds": {"first": seeds[0], "count": len(seeds)},
              "headless": {"makespans_s": headless.tolist(), "mean_s": float(headless.mean())},
              **reports, "faults": rows, "config": asdict(config),
              **provenance("aope_trainer.evaluation.fault_study", argv)}
    print(f"faults injected {len(rows)} of {len(faulted.faults)}; logs in {directory}")
    if config.png:
        _plot(result, config.png)
    if config.json:
        write_json_atomic(config.json, result)
    return 0


main = command_main(FaultStudyConfig, "fault_study", __doc__, _run,
                    errors=(OrderDataError, PolicyError, SimError, ValueError, RuntimeError))


if __name__ == "__main__":
    raise SystemExit(main())

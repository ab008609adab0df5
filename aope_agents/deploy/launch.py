"""Start a deployment — the simulator node and the four agent nodes as five processes — and stop it cleanly.

    scripts/launch.sh [--orders LM] [--seed 1] [--episodes 1] [--policy F3-P7-R4-S2] [--real-time-factor 0]
                      [--viz-hz HZ [--foxglove PORT]] [--summary out.json] [--trace DIR]
                      [--record DIR [--recorder composed|standalone]] [--serve [--bag-per-request]]
                      [--fallback best|SPEC [--decision-deadline-ms 200]] [--swap-at "TIME:AGENT=SPEC;..."]
                      [--respawn N]

There is no ROS launch system in the wheels (STACK.md), so this is a small process supervisor. The nodes are
forked from one process that imported their modules once (aope_agents.deploy.forkserver): start-up CPU on two
cores. Discovery is by
announcement: the simulator starts its first episode once the four agents' latched policy announcements (and,
with --record, the recorder's ready announcement) arrived; 2 s after the launch without a first request, one
line on stderr names the agents the simulator still waits for. The recorder runs in the simulator's process
(aope_sim_node.recording.composed), or with --recorder standalone as a sixth process (aope_sim_node.recording.recorder).

The five nodes get the run id (parameter run_id), which binds them into one deployment
(aope_interfaces_py.deployment): two launches on one ROS domain without --instance each give their own results.

With --serve the simulator stays up after the start episodes (--episodes, 0 allowed) and runs the seeds asked
for on its run_episodes topic (`scripts/aope_ctl.sh run-episodes SEED…`), printing a result line for each,
until Ctrl-C/SIGTERM, which is then the normal end (exit 0). With --record DIR --bag-per-request each request's
episodes go into a bag of their own, DIR/request_<id>, closed when the request's last episode has ended; the
simulator then says so on run_episodes_done, naming the bag (what `train.sh --collect ros` waits for).

With --fallback the simulator answers a decision itself with the agent's fallback policy (best: the order set's best
rules, or a SPEC of policies the compiled core plays) when the agent's answer is not in by --decision-deadline-ms
(wall time), the agent is lost (no answer for --agent-lost-timeout-s) or its answer is rejected; each such decision
is flagged in decision_applied.fallback, counted in the result lines and the summary (aope_sim_node.episode.fallback).
--swap-at switches agents' policies at given sim times in every episode (aope_agents.policies.schedule).

With --respawn N an agent node or the standalone recorder that ends before the end is restarted instead, up to N
times each, after a backoff, with one line each time (`launch: aope-pc killed by SIGKILL (log …): restarting it in
0.5 s (restart 1 of 3)`) and an entry of the summary's `restarts` (aope_agents.deploy.respawn): an agent answers
with the policy it had (a live swap included), the simulator sends it its pending request again once it announces
itself; a recorder continues the bag with a file of its own (what no recorder ran for is reported lost). The
simulator is never restarted; another node's end stops the deployment (below) once it has no restart left, but
with --fallback an agent's does not: the simulator's fallback answers that agent's decisions from then on, at once
as a lost agent's (launch tells it in the run directory's ended_agents.json), said in one line (`launch: aope-pc
killed by SIGKILL (log …): the simulator's fallback answers its decisions from now on`) and listed in the summary's
`left_to_fallback`.

A node ended by a signal (SIGKILL) cannot remove its Fast DDS shared-memory files: the supervisor, which notes
each node's files by its PID while it runs, removes them (aope_agents.deploy.shm).

On success, on Ctrl-C/SIGTERM and as soon as any node exits before the end (its reason, the last error line of
its log, is printed), every process gets SIGINT, then SIGTERM after --grace-s, so that rclpy shuts down cleanly
and leaves no Fast DDS file in /dev/shm; the children also get SIGTERM if this supervisor dies. Each node's
output goes to <run dir>/<node>.log; one result line per episode is printed (`episode i/N ...`, i from 1), and,
on stderr, the running episode's sim time after every 5 wall seconds of it (paced or slow episodes). The summary
has the `episodes` list of evaluate.sh --json plus the ROS figures (start-up: launch to first request; shut-down:
last episode end to every process stopped; episode wall times, round-trip latencies).

Exit codes: 0 success; 1 an agent node (without --fallback) or the standalone recorder exited before the end with
no restart left, a node could not be started, or episodes are missing; a failed simulator's own code passes
through: 2 bad configuration, 3 agents missing at start, 4 agent lost mid-episode, 5 the composed recorder
failed, 6 the composed recording lost a message or an episode end, 7 a second simulator in the deployment
(aope_sim_node.ros.node, aope_sim_node.recording.composed); 2 also for bad arguments; 8 a node (the simulator
too) was ended by a signal that launch did not send, said in one line (`launch: aope-sim killed by SIGKILL`);
130/143 stopped by SIGINT/SIGTERM (without --serve).
"""

from __future__ import annotations

import compileall
import dataclasses
import os
import re
import secrets
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from aope_agents.learned.policy import bundled_checkpoint
from aope_agents.policies.errors import PolicyError, PolicySpecError
from aope_agents.policies.defaults import DEFAULT_POLICY, default_policy
from aope_agents.policies.registry import JointPolicy, resolve
from aope_agents.policies.schedule import parse_swaps, with_swaps
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.topics import AOPE_NAMESPACE, RECORDER_NODE, SIM_NODE, agent_node_name, normalize_instance
from aope_sim_node.episode.fallback import Fallback, fallback_parameter
from aope_sim_node.episode.side_channel import (ENDED_AGENTS_FILE, PROGRESS_FILE, RESULTS_FILE, ResultsFollower,
                                                read_progress, write_ended_agents)
from aope_interfaces_py.param_fields import ConfigError
from aope_sim_node.ros.config import ANNOUNCED_POLICY, SimConfig
from aope_sim_node.sim.contract import EpisodeEnd, episode_json, episode_line, episode_seeds
from aope_sim_node.sim.orders import OrderDataError, OrderSet, OrdersConfig
from aope_interfaces_py.cli import check_output_directory, check_output_file, command_main, exit_now, option
from aope_interfaces_py.provenance import provenance
from aope_interfaces_py.files import write_json_atomic
from aope_agents.deploy.forkserver import ForkServer, ForkServerError, NodeProcess, process_name
from aope_agents.deploy.respawn import Respawns, policy_file
from aope_agents.deploy.shm import NodeShm

__all__ = ["EXIT_NODE_KILLED", "LAUNCH_FRAMEWORK", "LaunchConfig", "Deployment", "failure_reason", "main"]

LAUNCH_FRAMEWORK = "cdsc"
"""launch's default policy: the framework whose policy is bundled for the order set in use (the paper's best)."""
EXIT_NODE_KILLED = 8
"""A node was ended by a signal this supervisor did not send (a node's own codes pass through, so a signal's
negative returncode must not: it would come out as 256 - n)."""
RECORDER_MODULE = "aope_sim_node.recording.recorder"
RECORDERS = ("composed", "standalone")
RUNS_DIR = Path(__file__).resolve().parents[2] / "runs" / "ros"
"""Default parent of the run directories (runs/ is not tracked by git)."""
_POLL_S = 0.05
"""Longest wait between two looks at the results file; a process's exit ends the wait at once (the fork
server's report)."""
_PROGRESS_EVERY_S = 5.0
"""A running episode's sim time is shown (stderr) after every so many wall seconds of it: paced and slow episodes
only, a fast lockstep one has ended long before."""
_SLOW_START_S = 2.0
"""Without a first request this long after the launch, launch says once what the simulator still waits for."""
_SHM_MAPS_EVERY_S = 5.0
"""The nodes' own shared-memory files are noted at every turn of the loop (a node makes them at its start, and may
be killed right after), the ports they map only this often (a port more for each participant a node sends to; the
nodes' own are noted as they are made, and the survivors' maps are read once more before the end)."""
_LOG_STAMP = re.compile(r"^\[(\w+)\] \[[0-9.]+\] ")
"""The level and wall-clock stamp that start each line of a node's ROS log."""
_NODE_PACKAGES = ("aope_interfaces_py", "aope_sim_node", "aope_agents")
_SINGLE_THREADED = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
"""A node's numpy work is on single decisions: a BLAS or OpenMP thread pool per process would only cost
start-up CPU (measured: ~0.12 s per node on 2 cores) and contend with the four other nodes."""


_SIM_FIELDS = {spec.name: spec for spec in dataclasses.fields(SimConfig)}


def sim_option(name: str, help: str | None = None) -> Any:
    """A launch.sh option that is passed on as the simulator node's parameter `name`: SimConfig's default, range
    and description (`help` replaces the description where the command line says more)."""
    spec = _SIM_FIELDS[name]
    return dataclasses.field(default=spec.default, metadata={
        **spec.metadata, "help": help or spec.metadata["help"], "sim_parameter": True})


@dataclass(frozen=True)
class LaunchConfig(OrdersConfig):
    """Options of scripts/launch.sh."""

    seed: int = sim_option("seed")
    episodes: int = sim_option("episodes", help="number of episodes")
    policy: str | None = option(None, help="policy spec of aope_agents.policies.registry, joint or per agent "
                                           f"(fr=...,pc=...,pr1=...,pr2=...); default: {LAUNCH_FRAMEWORK}, the "
                                           "policy bundled for the orders, else the rule sweep's best combination "
                                           "for them, else " + DEFAULT_POLICY)
    real_time_factor: float = sim_option("real_time_factor")
    viz_hz: float = sim_option("viz_hz", help="publish the warehouse on <instance>/aope/sim/markers (visualization_msgs/"
                                              "MarkerArray) and each unit's status on .../sim/status (diagnostic_msgs/"
                                              "DiagnosticArray) HZ times per wall second (needs --real-time-factor)")
    foxglove: int = sim_option("foxglove", help="serve the scene and statuses live to the Foxglove app on "
                                                "ws://127.0.0.1:PORT (needs --viz-hz; layout: aope_sim_node/viz/"
                                                "foxglove_layout.json)")
    summary: str | None = option(None, help="write the run's results as JSON to this file")
    trace: str | None = option(None, help="write each episode's decision trace (vectors format) into this directory")
    record: str | None = option(None, help="record every topic into this bag directory (aope_sim_node.recording.recorder)")
    recorder: str = option("composed", help="with --record: composed = the recorder in the simulator's process, "
                           "given every per-decision message in-process (aope_sim_node.recording.composed); standalone = "
                           "a process of its own that subscribes to every topic, as scripts/record.sh")
    run_dir: str | None = option(None, help="directory for the node logs (default <repository>/runs/ros/<date>-"
                                            "<run id>)")
    instance: str = option("", help="instance namespace in front of /aope (several deployments in one domain)")
    run_id: int | None = option(None, help="run id carried by every episode message (default: random)")
    backend: str = sim_option("backend")
    announce_timeout_s: float = sim_option("announce_timeout_s")
    answer_timeout_s: float = sim_option("answer_timeout_s")
    grace_s: float = option(5.0, help="seconds between SIGINT and SIGTERM (and SIGTERM and SIGKILL) when stopping")
    quiet: bool = option(False, help="no result line per episode")
    serve: bool = sim_option("serve", help="after the start episodes (--episodes, may be 0) keep the simulator up, "
                                          "running the seeds sent on its run_episodes topic (scripts/aope_ctl.sh "
                                          "run-episodes SEED...) until Ctrl-C")
    bag_per_request: bool = option(False, help="with --serve --record DIR: one bag per run_episodes request, "
                                               "DIR/request_<id>, closed when its last episode has ended")
    fallback: str | None = option(None, help="best | SPEC: the simulator answers a decision itself with this policy "
                                             "when the agent's answer misses --decision-deadline-ms, the agent is "
                                             "lost or its answer is rejected; best = the order set's best rules (the "
                                             "rule sweep's), SPEC a joint spec of policies the compiled core plays "
                                             "(rules, first-valid, last-valid, random:N)")
    decision_deadline_ms: float = sim_option("decision_deadline_ms")
    agent_lost_timeout_s: float = sim_option("agent_lost_timeout_s")
    swap_at: str | None = option(None, help="TIME:AGENT=SPEC;...: switch AGENT (fr, pc, pr1, pr2) to SPEC at its "
                                            "first request with frame >= 10*TIME (TIME in sim seconds), in every "
                                            "episode; each episode starts with --policy again")
    respawn: int = option(0, help="restart an agent node, or the standalone recorder, that ends before the end, up "
                                  "to N times each, after a backoff (0.5 s, doubling up to 4 s): an agent with the "
                                  "policy it had (a live swap included), a recorder with a new file in the same bag "
                                  "(aope_agents.deploy.respawn); 0: any node's end stops the deployment (with "
                                  "--fallback an agent's does not: the fallback answers for it)")

    def __post_init__(self) -> None:
        if self.episodes < (0 if self.serve else 1):
            raise ValueError(f"--episodes must be >= {0 if self.serve else 1}, got {self.episodes}")
        episode_seeds(self.seed, self.episodes)
        for name in self.sim_parameters(every=True):
            value, low, high = getattr(self, name), _SIM_FIELDS[name].metadata["min"], _SIM_FIELDS[name].metadata["max"]
            flag = "--" + name.replace("_", "-")
            if low is not None and value < low:
                raise ValueError(f"{flag} must be >= {low}, got {value}")
            if high is not None and value > high:
                raise ValueError(f"{flag} must be <= {high}, got {value}")
        if self.viz_hz > 0 and self.real_time_factor == 0:
            raise ValueError("--viz-hz needs --real-time-factor > 0: the scene is published in paced runs only "
                             "(lockstep runs stay untouched)")
        if self.fallback and self.trace and self.real_time_factor > 0:
            raise ValueError("--trace with --fallback needs --real-time-factor 0: in a paced run sim time runs on while "
                             "an answer is late, so the episodes are no lockstep episodes a trace could replay")
        if self.foxglove and self.viz_hz == 0:
            raise ValueError("--foxglove needs --viz-hz HZ: the live server serves the scene the simulator publishes")
        if self.recorder not in RECORDERS:
            raise ValueError(f"--recorder must be one of {', '.join(RECORDERS)}, got {self.recorder!r}")
        if self.respawn < 0:
            raise ValueError(f"--respawn must be >= 0, got {self.respawn}")
        if self.grace_s <= 0:
            raise ValueError(f"--grace-s must be > 0, got {self.grace_s}")
        if self.run_id is not None and not 0 <= self.run_id <= 2**53:
            raise ValueError(f"--run-id must be in 0..2^53, got {self.run_id}")
        normalize_instance(self.instance)
        check_output_directory("--run-dir", self.run_dir)
        in_run_dir = self.summary is not None and self.run_dir is not None and Path(self.summary).parent == Path(
            self.run_dir)
        if not in_run_dir:  # the run directory is made before the summary is written
            check_output_file("--summary", self.summary)
        check_output_directory("--trace", self.trace)
        check_output_directory("--record", self.record, new=True)
        if self.bag_per_request and not (self.serve and self.record and self.recorder == "composed"):
            raise ValueError("--bag-per-request needs --serve and --record DIR with the composed recorder")

    def sim_parameters(self, every: bool = False) -> dict[str, Any]:
        """The options that are simulator parameters (sim_option), by name: those set to other than the node's
        default (what a launch passes on), or `every` one."""
        return {spec.name: getattr(self, spec.name) for spec in dataclasses.fields(self)
                if spec.metadata.get("sim_parameter") and (every or getattr(self, spec.name) != spec.default)}


@dataclass
class _Process:
    name: str
    log_path: Path
    handle: NodeProcess
    module: str
    parameters: dict[str, Any]
    restarts: int = 0


class Deployment:
    """The supervised processes of one run."""

    def __init__(self, config: LaunchConfig, run_dir: Path, run_id: int, policy: str, policy_label: str,
                 env: dict[str, str] | None = None, fallback: str | None = None) -> None:
        self.config = config
        self.policy = policy
        self.fallback = fallback
        """the simulator's `fallback` parameter (aope_sim_node.episode.fallback), None: none"""
        self.run_dir = run_dir
        self.run_id = run_id
        self.policy_label = policy_label
        self.results_path = run_dir / RESULTS_FILE
        self.progress_path = run_dir / PROGRESS_FILE
        self.ended_agents_path = run_dir / ENDED_AGENTS_FILE
        self.processes: list[_Process] = []
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.env.setdefault("ROS_LOG_DIR", str(run_dir / "ros"))
        for name in _SINGLE_THREADED:
            self.env.setdefault(name, "1")
        self.namespace = f"{normalize_instance(config.instance)}/{AOPE_NAMESPACE}"
        self.standalone_recorder = bool(config.record) and config.recorder == "standalone"
        self.shm = NodeShm()
        """the nodes' Fast DDS files, removed where a killed node left them (aope_agents.deploy.shm)"""
        self._server: ForkServer | None = None

    def _ros_args(self, parameters: dict[str, Any]) -> list[str]:
        # the node's console output is its log (<run dir>/<node>.log): no second log file per node
        args = ["--ros-args", "--disable-external-lib-logs", "-r", f"__ns:={self.namespace}"]
        for name, value in parameters.items():
            if value is None:
                continue
            text = ("true" if value else "false") if isinstance(value, bool) else str(value)
            args += ["-p", f"{name}:={text}"]
        return args

    def start(self, name: str, module: str, parameters: dict[str, Any], restarts: int = 0) -> None:
        """Start one node of the deployment, bound to it by the run id (`restarts`: the times it was restarted,
        each start with a log of its own, <name>.<restarts>.log)."""
        if self._server is None:
            if sys.flags.dont_write_bytecode:
                # the server would not write the nodes' bytecode either, and compile every module at every start
                root = Path(__file__).resolve().parents[2]
                for package in _NODE_PACKAGES:
                    compileall.compile_dir(root / package, quiet=1)
            self._server = ForkServer(self.env, self.run_dir / "forkserver.log")
        log_path = self.run_dir / (f"{name}.{restarts}.log" if restarts else f"{name}.log")
        argv = self._ros_args({"run_id": self.run_id, **parameters, **({"restarts": restarts} if restarts else {})})
        self.processes.append(_Process(name, log_path, self._server.start(name, module, argv, log_path), module,
                                       parameters, restarts))

    def restart(self, name: str) -> None:
        """Start node `name` again, once more restarted, with its parameters; an agent with the policy it had."""
        ended = self.process(name)
        self.processes.remove(ended)
        self.cleaned_up(ended)
        parameters = dict(ended.parameters)
        kept = policy_file(self.run_dir, name)
        if "policy_path" in parameters and kept.is_file():
            parameters["policy"] = kept.read_text(encoding="utf-8")
        self.start(name, ended.module, parameters, ended.restarts + 1)

    def start_all(self) -> None:
        config = self.config
        orders = {"orders": config.orders, "locations": config.locations}
        if self.standalone_recorder:
            self.start(RECORDER_NODE, RECORDER_MODULE, {"output": config.record, **orders, "t_ofs": config.t_ofs})
        for agent in AgentId:
            name = agent_node_name(agent)
            self.start(name, "aope_agents.ros.node", {"role": AGENT_NAMES[agent], **orders, "policy": self.policy,
                                                      "swap_at": config.swap_at,
                                                      "policy_path": str(policy_file(self.run_dir, name))})
        composed = bool(config.record) and not self.standalone_recorder
        self.start(SIM_NODE, "aope_sim_node.recording.composed" if composed else "aope_sim_node.ros.node", {
            **({"output": config.record, "split_requests": config.bag_per_request} if composed else {}),
            **orders, "t_ofs": config.t_ofs, **config.sim_parameters(),
            "wait_for_recorder": bool(config.record), "trace_dir": config.trace,
            "results_path": str(self.results_path), "progress_path": str(self.progress_path),
            "policy_label": self.policy_label, "fallback": self.fallback,
            "ended_agents_path": str(self.ended_agents_path) if self.fallback else None})

    def leave_to_fallback(self, respawns: Respawns, process: _Process, reason: str, now_s: float) -> str:
        """Agent node `process` ended for good: the simulator is told (its fallback answers that agent's decisions at
        once, as a lost agent's); the line that says so."""
        line = respawns.leave_to_fallback(process.name, reason, now_s)
        roles = {agent_node_name(agent): AGENT_NAMES[agent] for agent in AgentId}
        write_ended_agents(self.ended_agents_path, [roles[name] for name in respawns.left])
        return line

    def process(self, name: str) -> _Process:
        return next(p for p in self.processes if p.name == name)

    def note_shm(self, read_maps: bool) -> None:
        """Note the shared-memory files of the running nodes (NodeShm.note: a killed node's are known only so)."""
        self.shm.note([p.handle.pid for p in self.processes if p.handle.poll() is None], read_maps)

    def cleaned_up(self, process: _Process) -> None:
        """`process` has ended: a signal's end (SIGKILL) left its participant segments behind, which go now."""
        if process.handle.wait() < 0:
            self.shm.remove_owned(process.handle.pid)
        else:
            self.shm.forget(process.handle.pid)

    def wait_for_exit(self, processes: list[_Process], timeout_s: float) -> None:
        """Until one of `processes` exits or `timeout_s` passes."""
        if self._server is not None and timeout_s > 0 and any(p.handle.poll() is None for p in processes):
            self._server.wait_for_reports(timeout_s)  # each report is a node's end

    def first_failure(self, respawns: Respawns) -> _Process | None:
        """A node other than the simulator that exited on its own, and does not wait for its restart (the
        simulator's exit is handled apart)."""
        return next((p for p in self.processes if p.name != SIM_NODE and p.handle.poll() is not None
                     and not respawns.waiting(p.name)), None)

    def stop(self, order: list[str] | None = None) -> list[str]:
        """SIGINT, then SIGTERM, then SIGKILL, each after the grace period; returns the names that needed more
        than SIGINT. `order` stops those names first, one after the other (e.g. the simulator before the
        recorder, so that the recorder drains the last messages)."""
        needed_more = []
        # the nodes still running map every port a killed one had mapped, those first mapped since the last note too
        self.note_shm(read_maps=True)
        groups = [[p for p in self.processes if p.name == name] for name in order or []]
        groups.append([p for p in self.processes if p.name not in (order or [])])
        for group in groups:
            for stop_signal in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
                running = [p for p in group if p.handle.poll() is None]
                if not running:
                    break
                if stop_signal != signal.SIGINT:
                    needed_more += [f"{p.name} ({stop_signal.name})" for p in running]
                for p in running:
                    p.handle.send_signal(stop_signal)
                deadline = time.monotonic() + self.config.grace_s
                while time.monotonic() < deadline and any(p.handle.poll() is None for p in running):
                    self.wait_for_exit(running, deadline - time.monotonic())
        for p in self.processes:
            self.cleaned_up(p)
        if self._server is not None:
            self._server.close()
        self.shm.remove_unused_ports()  # after a kill: the ports no one maps now
        return needed_more


def failure_reason(path: Path) -> str:
    """Why a node ended, from its log: the last [ERROR] or [FATAL] line, else the last line that is no ROS
    [INFO]/[WARN]/[DEBUG] line (a message or traceback on stderr); the stamp left out."""
    try:
        lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except OSError as error:
        return f"its log cannot be read ({error})"
    levels = [(match.group(1) if (match := _LOG_STAMP.match(line)) else None, line) for line in lines]
    for wanted in (("ERROR", "FATAL"), (None,)):
        found = [line for level, line in levels if level in wanted]
        if found:
            return _LOG_STAMP.sub(r"[\1] ", found[-1])
    return "its log holds no error line"


class _StartupWatch:
    """Says once, on stderr, which agents the simulator still waits for when its first request is slow to come
    (read from its log: each accepted announcement is a line there)."""

    def __init__(self, sim_log: Path, launched_s: float) -> None:
        self.sim_log = sim_log
        self.launched_s = launched_s
        self.done = False

    def check(self) -> None:
        waited_s = time.monotonic() - self.launched_s
        if self.done or waited_s < _SLOW_START_S:
            return
        self.done = True
        try:
            log = self.sim_log.read_text(errors="replace")
        except OSError:  # not started yet
            log = ""
        missing = [agent_node_name(agent) for agent in AgentId
                   if f"{AGENT_NAMES[agent]} {ANNOUNCED_POLICY}" not in log]
        if missing:  # the first request waits for all four
            print(f"launch: no request {waited_s:.1f} s after the launch: the simulator waits for the policy"
                  f" announcements of {', '.join(missing)} (loading their policies, or discovery; logs"
                  f" {self.sim_log.parent})", file=sys.stderr, flush=True)


class _Progress:
    """The running episode's progress lines, from the progress file the simulator rewrites every second."""

    def __init__(self, path: Path, config: LaunchConfig) -> None:
        self.path = path
        self.total = "" if config.serve else f"/{config.episodes}"
        self.next_look_s = 0.0
        self.shown = (-1, 0)
        """(episode, lines shown of it)"""

    def line(self, ended: int) -> str | None:
        """The line due now, if any, `ended` episodes having ended so far."""
        now = time.monotonic()
        if now < self.next_look_s:
            return None
        self.next_look_s = now + 1.0  # the file changes once a second
        progress = read_progress(self.path)
        if progress is None:
            return None
        episode = progress.episode
        shown = self.shown[1] if self.shown[0] == episode else 0
        if episode < ended or progress.wall_s < (shown + 1) * _PROGRESS_EVERY_S:
            return None
        self.shown = (episode, shown + 1)
        return (f"episode {episode + 1}{self.total} seed {progress.seed}: running, sim {progress.sim_s:.0f} s "
                f"(wall {progress.wall_s:.0f} s)")


def _result_line(result: dict[str, Any], config: LaunchConfig) -> str:
    decisions = result["decisions"]
    latency = result.get("round_trip_ms", {})
    trouble = sum(result["rejected"].values()) + result["duplicates"] + result["resent"]
    fallbacks = result.get("fallbacks", {})
    end = EpisodeEnd(result["seed"], result["t_end"], decisions)
    return (episode_line(result["episode"] + 1, None if config.serve else config.episodes, end) +
            f", wall {result['wall_s']:.3f} s, round trip "
            f"p50 {latency.get('p50', float('nan')):.3f} ms p99 {latency.get('p99', float('nan')):.3f} ms"
            + (f", rejected {sum(result['rejected'].values())} duplicates {result['duplicates']} re-sent "
               f"{result['resent']}" if trouble else "")
            + (f", fallbacks {' '.join(f'{key} {n}' for key, n in fallbacks.items())}" if fallbacks else ""))


def _summary(config: LaunchConfig, argv: list[str], run_dir: Path, run_id: int, policy: JointPolicy,
             orders_id: dict[str, object], launched_s: float, stopped_s: float,
             results: list[dict[str, Any]], fallback: dict[str, Any] | None, respawns: Respawns) -> dict[str, Any]:
    samples = np.asarray([v for r in results for v in r["round_trip_samples_ms"]])
    latency = ({f"p{q}_ms": float(np.percentile(samples, q)) for q in (50, 95, 99)} if samples.size else {})
    return {
        "orders": config.orders,
        "orders_id": orders_id,
        "policy": policy.name,
        "policies": policy.provenance,
        **provenance("aope_agents.deploy.launch", argv),
        "run_id": run_id,
        "run_dir": str(run_dir),
        "episodes": [episode_json(EpisodeEnd(r["seed"], r["t_end"], r["decisions"])) for r in results],
        "restarts": respawns.summary(),
        "left_to_fallback": respawns.left_summary(),
        "ros": {
            "startup_s": results[0]["first_request_monotonic_s"] - launched_s if results else None,
            "shutdown_s": stopped_s - results[-1]["ended_monotonic_s"] if results else None,
            "episode_wall_s": [r["wall_s"] for r in results],
            "round_trip": latency | {"decisions": int(samples.size)},
            "rejected": {reason: sum(r["rejected"][reason] for r in results) for reason in
                         (results[0]["rejected"] if results else {})},
            "duplicates": sum(r["duplicates"] for r in results),
            "resent": sum(r["resent"] for r in results),
            "fallbacks": _summed(r.get("fallbacks", {}) for r in results),
        },
        **({"fallback": fallback} if fallback else {}),
        **({"swap_at": config.swap_at} if config.swap_at else {}),
    }


def _summed(counts: Any) -> dict[str, int]:
    """Count maps added key by key, in the order the keys first occur."""
    total: dict[str, int] = {}
    for count in counts:
        for key, n in count.items():
            total[key] = total.get(key, 0) + n
    return total


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:  # a real-time signal has no name of its own
        return f"signal {number}"


def _end_reason(process: _Process) -> tuple[str, int]:
    """Why `process`, which has ended, did so before the deployment's end (a failure, or a signal from outside),
    in one line; and the launch's exit code for it."""
    code = process.handle.wait()
    if process.handle.lost:
        return (f"launch: the fork server ended, and with it {process_name(process.name)} (see "
                f"{process.handle.server.log_path})", 1)
    if code < 0:
        return (f"launch: {process_name(process.name)} killed by {_signal_name(-code)} (log {process.log_path})",
                EXIT_NODE_KILLED)
    if process.name == SIM_NODE:
        return (f"launch: the simulator exited with code {code}: {failure_reason(process.log_path)} (log "
                f"{process.log_path})", code)
    return (f"launch: node {process.name} exited with code {code} before the end: "
            f"{failure_reason(process.log_path)} (log {process.log_path})", 1)


def _early_end(process: _Process) -> int:
    """Say why `process` ended before the deployment's end (_end_reason); the launch's exit code."""
    line, code = _end_reason(process)
    print(line, file=sys.stderr)
    return code


class _Stop(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_stop(signum: int, frame: FrameType | None) -> None:
    raise _Stop(signum)


def _launch_default(orders: OrderSet) -> str:
    """The bundled CDSC policy of the order set, else its best rules, said in one line (stderr)."""
    try:
        bundled_checkpoint(LAUNCH_FRAMEWORK, orders)
        return LAUNCH_FRAMEWORK
    except PolicySpecError:
        rules = default_policy(orders)
        print(f"launch: no {LAUNCH_FRAMEWORK} policy is bundled for {orders.name}; running the best rules {rules}",
              file=sys.stderr)
        return rules


def _fallback_policies(spec: str, orders: OrderSet) -> tuple[str, ...]:
    """The built-in policy id per agent of --fallback best|SPEC (PolicySpecError for a policy the core cannot play)."""
    joint = resolve(default_policy(orders) if spec == "best" else spec, orders)
    if joint.builtin_ids is None:
        raise PolicySpecError(f"--fallback {spec!r}: the simulator plays its fallback in the compiled core, which "
                              f"plays rules, first-valid, last-valid and random:N only, not {joint.name!r}")
    return joint.builtin_ids


def run(config: LaunchConfig, argv: list[str]) -> int:
    launched_s = time.monotonic()
    try:
        orders = config.load_orders()
        policy = config.policy or _launch_default(orders)
        joint = resolve(policy, orders)
        policy_label = joint.name
        with_swaps(joint, parse_swaps(config.swap_at), orders)  # every swap's spec resolves, before anything starts
        fallback = None
        if config.fallback is not None:
            fallback = fallback_parameter(_fallback_policies(config.fallback, orders))
            Fallback.from_parameters(fallback, config.decision_deadline_ms, config.agent_lost_timeout_s)
    except (OrderDataError, PolicyError, ConfigError) as error:
        print(f"launch: {error}", file=sys.stderr)
        return 2
    run_id = config.run_id if config.run_id is not None else secrets.randbelow(2**53)
    run_dir = Path(config.run_dir or RUNS_DIR / f"{time.strftime('%Y%m%d-%H%M%S')}-{run_id:x}")
    run_dir.mkdir(parents=True, exist_ok=True)
    for directory in (config.trace, config.record and Path(config.record).parent):
        if directory:
            Path(directory).mkdir(parents=True, exist_ok=True)
    deployment = Deployment(config, run_dir, run_id, policy, policy_label, fallback=fallback)
    reader = ResultsFollower(deployment.results_path)
    progress = _Progress(deployment.progress_path, config)
    respawns = Respawns(config.respawn, launched_s)
    maps_read_s = 0.0
    previous = {s: signal.signal(s, _raise_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        deployment.start_all()
        sim = deployment.process(SIM_NODE)
        startup = _StartupWatch(sim.log_path, launched_s)
        while True:
            for result in reader.poll():
                if not config.quiet:
                    print(_result_line(result, config), flush=True)
            if not config.quiet and (line := progress.line(len(reader.results))):
                print(line, file=sys.stderr, flush=True)
            startup.check()
            read_maps = time.monotonic() >= maps_read_s + _SHM_MAPS_EVERY_S
            deployment.note_shm(read_maps)
            if read_maps:
                maps_read_s = time.monotonic()
            failed = deployment.first_failure(respawns)
            if failed is not None:
                reason, code = _end_reason(failed)
                now_s = time.monotonic()
                line = respawns.schedule(failed.name, failed.handle.returncode, failed.handle.lost, reason, now_s)
                if line is None and fallback is not None and failed.name != RECORDER_NODE:
                    line = deployment.leave_to_fallback(respawns, failed, reason, now_s)
                print(line or reason, file=sys.stderr, flush=True)
                if line is None:
                    break
                code = 0
            for name in respawns.due(time.monotonic()):
                deployment.restart(name)
            if sim.handle.poll() is not None:
                reader.poll()
                code = _early_end(sim) if sim.handle.returncode != 0 else 0
                break
            deployment.wait_for_exit(deployment.processes, _POLL_S)
    except _Stop as stop:
        print(f"launch: {stop} received: stopping the nodes", file=sys.stderr)
        code = 0 if config.serve else 128 + stop.signum
    except ForkServerError as error:
        print(f"launch: {error}", file=sys.stderr)
        code = 1
    finally:
        # ignore further Ctrl-C while stopping: a second one must not leave processes behind
        for s in previous:
            signal.signal(s, signal.SIG_IGN)
        forced = deployment.stop(order=[SIM_NODE, RECORDER_NODE])
        stopped_s = time.monotonic()
        for s, handler in previous.items():
            signal.signal(s, handler)
    for result in reader.poll():
        if not config.quiet:
            print(_result_line(result, config), flush=True)
    if forced:
        print(f"launch: had to force {', '.join(forced)}", file=sys.stderr)
    if deployment.standalone_recorder and code == 0:
        recorder = deployment.process(RECORDER_NODE)
        if recorder.handle.returncode != 0:
            print(f"launch: the recorder exited with code {recorder.handle.returncode}: "
                  f"{failure_reason(recorder.log_path)} (log {recorder.log_path})", file=sys.stderr)
            code = 1
    finished = len(reader.results)
    if code == 0 and (finished < config.episodes if config.serve else finished != config.episodes):
        print(f"launch: {len(reader.results)} of {config.episodes} episodes finished (log "
              f"{deployment.process(SIM_NODE).log_path})", file=sys.stderr)
        code = 1
    if config.summary:
        fallback_summary = None if fallback is None else {
            "policies": dict(zip(AGENT_NAMES, fallback.split(","), strict=True)),
            "decision_deadline_ms": config.decision_deadline_ms}
        write_json_atomic(config.summary, _summary(config, argv, run_dir, run_id, joint, orders.id(),
                                                   launched_s, stopped_s, reader.results, fallback_summary,
                                                   respawns))
    print(f"launch: logs in {run_dir}" + (f", summary {config.summary}" if config.summary else ""), file=sys.stderr)
    return code



main = command_main(LaunchConfig, "launch.sh", __doc__, run)


if __name__ == "__main__":
    exit_now(main())

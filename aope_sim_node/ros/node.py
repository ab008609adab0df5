"""The simulator as a ROS 2 node: the clock source, asking the four agent nodes for every decision.

    python -m aope_sim_node.ros.node --ros-args -p orders:=LM -p seed:=1 -p episodes:=1

Lockstep by default: each decision request waits for its answer (`real_time_factor` > 0 paces sim time
against wall time instead of running as fast as possible). Before the first request the node waits until all
four agents have announced their policy (latched policy_info), never by counting subscribers; an agent that
does not announce within `announce_timeout_s` ends the node with exit code 3 and a message naming it. A recorder
running already (announced on this machine, aope_interfaces_py.domain, or found as a publisher on recorder/ready)
is waited for too, until it announces that it is ready, at most `recorder_timeout_s` after the agents (then with a
warning), so that it records the whole run.

Answers are checked (aope_interfaces_py.codec, then episode, k, range and mask); a refused answer is logged
with its reason and counted in the episode_end message, and the request stays pending. A pending request is
sent again every `answer_timeout_s` (and at once when its agent re-announces itself, e.g. after a restart),
so an agent killed and restarted mid-episode loses no decision and none is applied twice; after
`agent_lost_timeout_s` without an answer the node gives up with exit code 4. With a `fallback` policy the node
answers a late, lost or rejected agent's decision itself instead (aope_sim_node.episode.fallback), flagged in
decision_applied.fallback and counted per agent (`SimNode.fallback_counts`). With a fallback in a paced run, sim time
keeps its pace while an answer is late: the world runs on (Simulator.run_until) with the deciding unit waiting for
its controller, other agents' decisions reached meanwhile are asked for as usual (so several agents, one decision
each, can be owed at once), and each answer is applied at the tick it came (Simulator.decide; README, "--fallback"),
which its decision_applied.applied_frame says (in lockstep: its request's frame).

It runs `episodes` episodes (seeds seed, seed+1, ...) and exits 0, or with `serve:=true` stays up and runs
the episodes asked for on the run_episodes topic (a list of seeds per message, in the order they come); when a
request's last episode has ended it says so on run_episodes_done (with the request's closed bag when the
composed recorder splits its bags by request).

The node belongs to the deployment of its `run_id` (aope_interfaces_py.deployment): it takes only that run's
agents' announcements and answers, says once per run id when another deployment shares its topics, and ends
when a second simulator of its run appears. Exit codes: 0 done, 2 bad configuration, 3 agents missing at start,
4 agent lost mid-episode, 7 a second simulator in the deployment (EXIT_CONFLICT).

With viz_hz > 0 (paced runs only) it also publishes the scene on sim/markers and the units' statuses on sim/status,
as sim time reaches them, and with foxglove > 0 serves them live (aope_sim_node.viz.feed).

This module is the ROS side; what the node does with an episode is in aope_sim_node.episode, without ROS: the
ledger (episode start and end messages, counts), the answer checks, the start-up handshake, pacing, traces, the
side channel to launch.sh (results_path, progress_path) and the health it reports once a second on diagnostics
(aope_sim_node.episode.health, aope_interfaces_py.health).
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from rcl_interfaces.msg import SetParametersResult
from rosgraph_msgs.msg import Clock as ClockMsg
from diagnostic_msgs.msg import DiagnosticArray
from visualization_msgs.msg import MarkerArray

from aope_interfaces_py.agents import AGENT_NAMES, AgentId, tick_to_s
from aope_interfaces_py.deployment import EXIT_CONFLICT, Membership
from aope_interfaces_py.codec import (
    FALLBACK_NONE,
    ActionMsg,
    CodecError,
    DecisionAppliedMsg,
    DecisionRequestMsg,
    PolicyInfoMsg,
    ReadyMsg,
    RunEpisodesDoneMsg,
    RunEpisodesMsg,
    decode_serialized,
    encode_clock,
    encode_serialized,
    message_types,
)
from aope_interfaces_py.diagnostics import UnitStatus
from aope_interfaces_py.domain import announced_recorders
from aope_interfaces_py.health import start_health_reports
from aope_interfaces_py.memtrace import EpisodeSnapshots
from aope_interfaces_py.param_fields import ConfigError
from aope_interfaces_py.params import EXIT_CONFIG, declare_config, end_process, run_node, spin_until_done
from aope_interfaces_py.qos import CLOCK_QOS, COMMAND_QOS, DECISION_QOS, EPISODE_QOS, LATCHED_READER_QOS, VIZ_QOS
from aope_interfaces_py.topics import AOPE_NAMESPACE, SIM_NODE, Topics
from aope_sim_node.episode.answers import DUPLICATE, answer_refusal, undecodable
from aope_sim_node.episode.fallback import REJECTED, Fallback, FallbackGuard
from aope_sim_node.episode.handshake import StartupHandshake
from aope_sim_node.episode.health import SimHealth
from aope_sim_node.episode.ledger import EpisodeLedger, start_facts
from aope_sim_node.episode.pacing import next_clock_tick, pace_wait_s, paced_start_s, paced_tick
from aope_sim_node.episode.side_channel import (Progress, append_result, episode_result, read_ended_agents,
                                                write_progress)
from aope_sim_node.episode.tracing import EpisodeTrace
from aope_sim_node.ros.config import ANNOUNCED_POLICY, SimConfig
from aope_sim_node.sim.contract import SEED_LIMIT, DecisionRequest, EpisodeEnd, episode_seeds
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.viz.feed import VizFeed

__all__ = [
    "EXIT_AGENT_LOST",
    "EXIT_AGENTS_MISSING",
    "EXIT_CONFIG",
    "SimNode",
    "main",
]

EXIT_AGENTS_MISSING = 3
EXIT_AGENT_LOST = 4

M = TypeVar("M")
_WATCHDOG_PERIOD_S = 0.05
_PROGRESS_PERIOD_S = 1.0
"""Wall seconds between two rewrites of the progress file (progress_path)."""
_DELIVERY_TIMEOUT_S = 5.0
_RUN_ON_PERIOD_S = 0.002
"""With sim time running on while an answer is late (_Episode.keeps_pace): how often the world catches up with the
wall clock."""
_PENDING_DECISION_REFUSALS = ("out_of_range", "masked")
"""The refusals of an answer to the pending decision itself (answer_refusal gives them only then): with a fallback,
the fallback answers that decision."""


@dataclass
class _Pending:
    """The decision the simulator waits for."""

    request: DecisionRequest
    rule_features: bool
    first_sent_s: float
    last_sent_s: float
    attempt: int = 0
    sent: bytes = b""
    """The CDR bytes first sent for it (a trace is written from the messages sent)."""
    due_timer: Any = None
    """With a fallback: the timer that fires at its deadline."""
    observation: np.ndarray | None = None
    features: np.ndarray | None = None
    """The request's observation and rule features as first sent (a re-send of a deferred decision cannot ask the
    core, which has run on)."""
    global_state: np.ndarray | None = None
    """The critic state before the action, for the decision-applied message (built while the agent thinks)."""
    fallback_action: int = -1
    """With sim time running on: the fallback policy's answer, chosen as the request went out (the core plays its
    policies only for its pending decision)."""


@dataclass
class _Episode:
    """The running episode: its ledger (counts and messages) and the node's own bookkeeping of it."""

    ledger: EpisodeLedger
    request_id: int | None
    """the run_episodes request it belongs to (None: a start episode)"""
    started_s: float
    """Its wall start (monotonic), from which real_time_factor paces."""
    cpu_started_s: float
    """This process's CPU time at the start (the result reports the simulator node's CPU per episode)."""
    clock_tick: int = -1
    """Last tick sent on /clock."""
    applied: int = 0
    """Decisions applied so far: answers for a smaller k are duplicates."""
    round_trips_ms: list[float] = field(default_factory=list)
    trace: EpisodeTrace | None = None
    by_fallback: set[int] = field(default_factory=set)
    """The decisions (k) the fallback policy answered: an answer to one of them came too late."""
    keeps_pace: bool = False
    """With a fallback in a paced run: sim time runs on while an answer is late, the deciding unit waiting
    (Simulator.run_until, README "--fallback"); without, the simulator waits for every answer."""


class SimNode(Node):
    """Wraps aope_sim_node.sim.simulator.Simulator; see the module docstring."""

    def __init__(self) -> None:
        super().__init__(SIM_NODE, namespace=f"/{AOPE_NAMESPACE}", enable_rosout=False)
        self.tap: Callable[[str, bytes], None] | None = None
        """Gets (topic, CDR bytes) of every message this node publishes, just before it goes out, and of every
        answer it receives, before anything else is done with it: the recorder in this process
        (aope_sim_node.recording.composed)."""
        self.when_recorded: Callable[[tuple[int, int, int], Callable[[], None]], None] | None = None
        """With the composed recorder: given an ended episode's uid (before its end goes out) and the function that
        writes and logs its result, calls that function once the episode is in the bag file
        (recorder.RecorderNode.when_recorded), so that a result is never shown for an episode a crash can lose."""
        self.on_request_done: Callable[[int], str] | None = None
        """Called with a request id once the request's last episode ended, before run_episodes_done goes out;
        returns the request's closed bag (the composed recorder splitting its bags by request)."""
        self.config = declare_config(self, SimConfig)
        namespace = self.get_namespace()
        if not namespace.endswith(f"/{AOPE_NAMESPACE}"):
            raise ConfigError(f"node namespace {namespace!r} must end in /{AOPE_NAMESPACE} (remap it to "
                              f"<instance>/{AOPE_NAMESPACE})")
        self.topics = Topics(namespace[: -len(AOPE_NAMESPACE) - 1])
        self.orders = self.config.load_orders()
        self.sim = Simulator(self.orders, self.config.backend or None)
        fallback = Fallback.from_parameters(self.config.fallback, self.config.decision_deadline_ms,
                                            self.config.agent_lost_timeout_s)
        if fallback is not None and self.sim.backend != "cpp":
            raise ConfigError("parameter 'fallback': the fallback policies are played by the compiled core, not by "
                              f"the {self.sim.backend} backend")
        self._fallback = None if fallback is None else FallbackGuard(fallback)
        if fallback is not None and self.config.trace_dir and self.config.real_time_factor > 0:
            raise ConfigError("parameter 'trace_dir': with a fallback in a paced run sim time runs on while an answer "
                              "is late, so its episodes are no lockstep episodes a trace could replay")
        self.n_actions = self.sim.dims.n_actions
        self._start_facts = start_facts(self.orders, self.sim.backend)
        self.finished: Future = Future()
        """Completed with the exit code when the node is done."""
        # the t_ofs that counts: parameter 0 stands for the order set's own (LM 6.6, HM 6.4)
        shown = replace(self.config, t_ofs=self.orders.t_ofs)
        self.get_logger().info(f"config {shown}; orders {self.orders.id()}; backend {self.sim.backend}; "
                               f"topics under {self.topics.node_namespace}")

        self._request_pubs = [self._publisher(self.topics.request(a), DECISION_QOS) for a in AgentId]
        self._applied_pub = self._publisher(self.topics.applied, EPISODE_QOS)
        self._start_pub = self._publisher(self.topics.episode_start, EPISODE_QOS)
        self._end_pub = self._publisher(self.topics.episode_end, EPISODE_QOS)
        self._done_pub = self._publisher(self.topics.run_episodes_done, COMMAND_QOS)
        self._clock_pub = self.create_publisher(ClockMsg, self.topics.clock, CLOCK_QOS)
        float_array = message_types()[0]
        for agent in AgentId:
            self.create_subscription(float_array, self.topics.action(agent),
                                     lambda msg, agent=agent: self._on_action(agent, msg), DECISION_QOS,
                                     raw=True)
            self.create_subscription(float_array, self.topics.policy_info(agent),
                                     lambda msg, agent=agent: self._on_policy_info(agent, msg),
                                     LATCHED_READER_QOS, raw=True)
        # raw: the callbacks get the CDR bytes, decoded directly by the codec (no Python message objects)
        self.create_subscription(float_array, self.topics.run_episodes, self._on_run_episodes, COMMAND_QOS,
                                 raw=True)
        self.create_subscription(float_array, self.topics.recorder_ready, self._on_recorder_ready,
                                 LATCHED_READER_QOS, raw=True)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._watchdog = self.create_timer(_WATCHDOG_PERIOD_S, self._on_watchdog, clock=self._steady)
        self._pace_timer: Any = None
        self._real_time_factor = self.config.real_time_factor

        self._handshake = StartupHandshake(self.topics, self.orders, self.n_actions, self.config.wait_for_recorder,
                                           self.config.recorder_timeout_s, self.get_logger())
        self._policies = self._handshake.policies
        self._seeds: deque[tuple[int, int | None]] = deque(
            (seed, None) for seed in episode_seeds(self.config.seed, self.config.episodes))
        """(seed, request id) of the episodes to run, in order"""
        self._requests: dict[int, list[int]] = {}
        """request id → [episodes of it not ended yet, episodes in it]"""
        self._done_requests: deque[int] = deque(maxlen=RunEpisodesMsg.DONE_IDS_KEPT)
        self._episode_count = 0
        self._episode: _Episode | None = None
        self._waiting: dict[AgentId, _Pending] = {}
        """The decisions asked for and not applied yet, by agent: one, or several while sim time runs on."""
        self._run_on_timer: Any = None
        self._started_s = time.monotonic()
        self._announce_deadline_s = self._started_s + self.config.announce_timeout_s
        self._first_request_s: float | None = None
        self._results = Path(self.config.results_path) if self.config.results_path else None
        if self.config.progress_path:
            self.create_timer(_PROGRESS_PERIOD_S, self._write_progress, clock=self._steady)
        self.members = Membership(self, self.topics, self.config.run_id, SIM_NODE,
                                  lambda message: self._fail(EXIT_CONFLICT, message))
        self._viz: VizFeed | None = None
        if self.config.viz_hz > 0:  # the scene and unit statuses as sim time reaches them (paced runs only)
            self._viz = VizFeed(self.topics, self.orders, self.config.foxglove)
            self.sim.record_events(True)
            self._viz_pubs = {self.topics.markers: self.create_publisher(MarkerArray, self.topics.markers, VIZ_QOS),
                              self.topics.status: self.create_publisher(DiagnosticArray, self.topics.status, VIZ_QOS)}
            self.create_timer(1 / self.config.viz_hz, self._publish_viz, clock=self._steady)
        self._snapshots = EpisodeSnapshots.from_env(SIM_NODE)
        self.health = SimHealth(self.get_fully_qualified_name(), self.config.run_id, self.config.answer_timeout_s)
        start_health_reports(self, self.topics.diagnostics, self._health_status)

    def _publisher(self, topic: str, qos: Any) -> Any:
        return self.create_publisher(message_types()[0], topic, qos)

    @property
    def fallback_counts(self) -> dict[str, int]:
        """Decisions the fallback policy answered per agent name since the node started (0 without a fallback)."""
        return self._fallback.fallback_counts if self._fallback is not None else dict.fromkeys(AGENT_NAMES, 0)

    def tapped_topics(self) -> list[str]:
        """The topics whose messages the tap sees: all this node publishes, and the agents' answers."""
        return [*self.topics.per_episode(), *(self._viz_pubs if self._viz is not None else ())]

    def run(self) -> int:
        """Spin until the episodes are done and what was published is delivered; the exit code."""
        spin_until_done(self, self.finished)
        if self._viz is not None:
            self._publish_viz()
            self._viz.close()
        if not self.wait_for_delivery(_DELIVERY_TIMEOUT_S):
            self.get_logger().warn(f"some messages were not acknowledged by every subscriber within "
                                   f"{_DELIVERY_TIMEOUT_S} s of the end")
        return int(self.finished.result())

    def wait_for_delivery(self, timeout_s: float) -> bool:
        """Before exiting: wait until every subscriber (e.g. the recorder) acknowledged what was published, so
        that the last episode_end is not lost with the process. False if some were still unacknowledged."""
        deadline = time.monotonic() + timeout_s
        publishers = [*self._request_pubs, self._applied_pub, self._start_pub, self._end_pub, self._clock_pub,
                      *(self._viz_pubs.values() if self._viz is not None else ())]
        return all(p.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
                   for p in publishers)

    # ---- start-up: announcements -------------------------------------------------------------------------

    def _on_policy_info(self, agent: AgentId, message: bytes) -> None:
        topic = self.topics.policy_info(agent)
        try:
            info = decode_serialized(message, PolicyInfoMsg)
            if self.members.foreign(info.run, f"{AGENT_NAMES[agent]}'s announcement on {topic}"):
                return
            problem, previous = self._handshake.announced(agent, info)
        except CodecError as error:
            problem = str(error)
            self._handshake.refuse(agent, problem)
        if problem:
            self.get_logger().error(f"{topic}: announcement refused: {problem}")
            return
        if self._fallback is not None:
            self._fallback.heard_from(agent)
        self.get_logger().info(f"{topic}: {AGENT_NAMES[agent]} {ANNOUNCED_POLICY} {info.policy!r} (change "
                               f"{info.change}, from k {info.k_from}, rule features "
                               f"{'yes' if info.needs_rule_features else 'no'})")
        pending = self._waiting.get(agent)
        if pending is not None and previous is not None:
            # the agent restarted or swapped its policy: ask again now instead of waiting for the timeout
            self._send_request(pending, resend=True)
        self._maybe_start()

    def _decoded(self, message: bytes, kind: type[M], topic: str, refused: str = "") -> M | None:
        """The message decoded, or None with the codec's reason logged."""
        try:
            return decode_serialized(message, kind)
        except CodecError as error:
            self.get_logger().error(f"{topic}: {refused}{error}")
            return None

    def _on_recorder_ready(self, message: bytes) -> None:
        ready = self._decoded(message, ReadyMsg, self.topics.recorder_ready)
        if ready is None:
            return
        self.get_logger().info(f"{self.topics.recorder_ready}: {ready.role} {ready.node} (pid {ready.pid}) ready")
        self._handshake.recorder_ready(ready)
        self._maybe_start()

    def _maybe_start(self) -> None:
        if self._episode is None and self._ready() and self._seeds:
            self._start_episode(*self._seeds.popleft())

    def _ready(self) -> bool:
        topic = self.topics.recorder_ready
        return self._handshake.ready(time.monotonic(),
                                     lambda: (announced_recorders(topic), self.count_publishers(topic)),
                                     self._topics_unmatched_by)

    def _topics_unmatched_by(self, recorders: dict[int, str]) -> list[str]:
        """Our recorded topics whose publisher has not yet matched every subscription the graph shows of
        `recorders` (pid → node): the graph can list a subscription before the publisher has matched it."""
        nodes = {node for pid, node in recorders.items() if pid != os.getpid()}  # the composed one taps in-process
        if not nodes:
            return []
        unmatched = []
        for publisher in (*self._request_pubs, self._applied_pub, self._start_pub, self._end_pub, self._clock_pub):
            endpoints = self.get_subscriptions_info_by_topic(publisher.topic_name)
            subscribers = {f"{endpoint.node_namespace.rstrip('/')}/{endpoint.node_name}" for endpoint in endpoints}
            if not nodes <= subscribers or publisher.get_subscription_count() < len(endpoints):
                unmatched.append(publisher.topic_name)
        return unmatched

    def _on_run_episodes(self, message: bytes) -> None:
        request = self._decoded(message, RunEpisodesMsg, self.topics.run_episodes, "request refused: ")
        if request is None:
            return
        if not self.config.serve:
            self.get_logger().warn(f"{self.topics.run_episodes}: request {request.request_id} ignored: serve is "
                                   "false")
            return
        bad = [seed for seed in request.seeds if not 0 <= seed < SEED_LIMIT]
        if bad:
            self.get_logger().error(f"{self.topics.run_episodes}: request {request.request_id} refused: seeds must "
                                    f"be in 0..{SEED_LIMIT - 1}, got {bad}")
            return
        if request.request_id in self._requests:
            return  # its sender's repeat (RunEpisodesMsg.REPEAT_S)
        if request.request_id in self._done_requests:  # a late repeat, or a sender that reuses its ids
            self.get_logger().info(f"{self.topics.run_episodes}: request {request.request_id} ignored: that request "
                                   "is done (a new request needs a new id)")
            return
        self.get_logger().info(f"{self.topics.run_episodes}: request {request.request_id}: seeds {request.seeds}")
        self._requests[request.request_id] = [len(request.seeds)] * 2
        self._seeds.extend((seed, request.request_id) for seed in request.seeds)
        self._maybe_start()

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name == "real_time_factor":
                value = parameter.value
                if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                    return SetParametersResult(successful=False, reason=f"real_time_factor must be >= 0, got "
                                                                        f"{value!r}")
                if value == 0 and self._viz is not None:
                    return SetParametersResult(successful=False, reason="real_time_factor must stay > 0 while "
                                                                        "viz_hz publishes the scene")
                self._real_time_factor = float(value)
                if self._episode is not None:  # pace from here on, not from the episode's start
                    self._episode.started_s = paced_start_s(self._episode.clock_tick, self._real_time_factor,
                                                            time.monotonic())
        return SetParametersResult(successful=True)

    # ---- episodes ------------------------------------------------------------------------------------------

    def _start_episode(self, seed: int, request_id: int | None) -> None:
        ledger = EpisodeLedger(self.topics, self.config.run_id, self._episode_count, seed)
        episode = _Episode(ledger=ledger, request_id=request_id, started_s=time.monotonic(),
                           cpu_started_s=time.process_time(),
                           keeps_pace=self._fallback is not None and self._real_time_factor > 0)
        self._episode_count += 1
        self._episode = episode
        policies = {AGENT_NAMES[a]: self._policies[a].policy for a in AgentId}
        if self.config.trace_dir and not episode.keeps_pace:
            episode.trace = EpisodeTrace(self.config.trace_dir, self.orders.name, seed, self.config.policy_label,
                                         policies)
        self._publish(self._start_pub, self.topics.episode_start, ledger.start_message(self._start_facts, policies))
        self.get_logger().info(f"episode {episode.ledger.episode}: seed {seed}, policies {policies}")
        step = self.sim.reset(seed)
        self._capture_viz(new_episode=True)
        self._advance(step)

    def _advance(self, step: DecisionRequest | EpisodeEnd) -> None:
        """Move sim time to the next decision (or the end): /clock on the way, paced if real_time_factor > 0.

        The decision's own /clock goes out right after its request, to keep it off the round trip."""
        episode = self._episode
        if episode is None:
            return
        target = self.sim.tick if isinstance(step, DecisionRequest) else step.t_end
        rtf = self._real_time_factor
        while True:
            next_clock = next_clock_tick(episode.clock_tick, target)
            if rtf > 0 and (wait_s := pace_wait_s(episode.started_s, next_clock, rtf, time.monotonic())):
                self._pace_timer = self.create_timer(wait_s, lambda: self._on_pace(step), clock=self._steady)
                return
            if next_clock == target:
                break
            self._publish_clock(episode, next_clock)
        if isinstance(step, DecisionRequest):
            self._ask(step)
            self._publish_clock(episode, target)
        else:
            self._publish_clock(episode, target)
            self._end_episode(episode, step)

    def _on_pace(self, step: DecisionRequest | EpisodeEnd) -> None:
        if self._pace_timer is not None:
            self._pace_timer.cancel()
            self.destroy_timer(self._pace_timer)
            self._pace_timer = None
        self._advance(step)

    def _write_progress(self) -> None:
        """The running episode's sim time so far into the progress file (replaced whole: a reader never sees a
        part)."""
        episode = self._episode
        if episode is None:
            return
        write_progress(Path(self.config.progress_path), Progress(episode.ledger.episode, episode.ledger.seed,
                                                                 tick_to_s(max(episode.clock_tick, 0)),
                                                                 time.monotonic() - episode.started_s))

    def _publish_clock(self, episode: _Episode, tick: int) -> None:
        self._send(self._clock_pub, self.topics.clock, encode_clock(tick))
        episode.clock_tick = tick

    def _ask(self, request: DecisionRequest) -> None:
        now = time.monotonic()
        if self._first_request_s is None:
            self._first_request_s = now
            self.get_logger().info(f"first request {now - self._started_s:.3f} s after start")
        info = self._policies[request.agent]
        pending = _Pending(request=request, rule_features=info.needs_rule_features, first_sent_s=now,
                           last_sent_s=now)
        self._waiting[request.agent] = pending
        pending.sent = self._send_request(pending, resend=False)
        # built while the agent thinks: the critic state before the action, for the decision-applied message
        pending.global_state = self.sim.global_state()
        if self._fallback is not None:  # a timer, also for a lost agent: the caller publishes this decision's clock
            episode = self._episode
            if episode is not None and episode.keeps_pace:
                pending.fallback_action = self.sim.builtin_action(self._fallback.policy(request.agent))
                self._start_run_on()
            delay_s = 0.0 if self._fallback.lost(request.agent, now) else self._fallback.fallback.deadline_s
            pending.due_timer = self.create_timer(max(delay_s, 1e-4), lambda: self._on_due(pending),
                                                  clock=self._steady)

    def _send_request(self, pending: _Pending, resend: bool) -> bytes:
        """Publish the pending request (again, with the agent's current needs, when resend) and return it."""
        episode = self._episode
        if episode is None:
            raise RuntimeError("a decision is pending outside an episode")
        request = pending.request
        if resend:
            pending.attempt += 1
            pending.last_sent_s = time.monotonic()
            episode.ledger.resent += 1
            pending.rule_features = self._policies[request.agent].needs_rule_features
        else:
            pending.observation = self.sim.observation()
        if pending.features is None and (pending.rule_features or episode.keeps_pace):
            pending.features = self.sim.rule_features()  # the decision is the core's pending one (see _Pending)
        message = DecisionRequestMsg.trusted(  # the core's own arrays; the agents' decoding validates them
            run=self.config.run_id, episode=episode.ledger.episode, seed=episode.ledger.seed, k=request.k,
            agent=request.agent, conveyor=request.conveyor, frame=request.frame, attempt=pending.attempt,
            observation=pending.observation, mask=request.mask,
            rule_features=pending.features if pending.rule_features else None)
        return self._publish(self._request_pubs[request.agent], self.topics.request(request.agent), message)

    def _publish(self, publisher: Any, topic: str, message: Any) -> bytes:
        payload = encode_serialized(message)
        self._send(publisher, topic, payload)
        return payload

    def _send(self, publisher: Any, topic: str, payload: bytes, counted: bool = False) -> None:
        """Publish and count the message (`counted`: it is in the episode's counts already, or of a topic no
        count covers)."""
        if self.tap is not None:
            self.tap(topic, payload)  # first: the tap never sees an answer before its request
        publisher.publish(payload)
        if self._episode is not None and not counted:
            self._episode.ledger.published[topic] += 1

    def _capture_viz(self, new_episode: bool = False) -> None:
        """Hand the simulator's state after a reset or step to the scene feed (viz_hz), which publishes it once the
        clock gets there."""
        if self._viz is not None:
            self._viz.capture(self.sim.snapshot(), self.sim.drain_events(),
                              tuple(self._policies[agent].policy for agent in AgentId), new_episode)

    def _publish_viz(self) -> None:
        """The viz_hz timer: the scene and statuses sim time has reached (all of them between episodes); not
        counted (topic_kinds: not loss-checked)."""
        if self._viz is None:
            return
        episode = self._episode
        for topic, payload in self._viz.due(None if episode is None else episode.clock_tick):
            self._send(self._viz_pubs[topic], topic, payload, counted=True)

    # ---- answers -------------------------------------------------------------------------------------------

    def _on_action(self, agent: AgentId, message: bytes) -> None:
        received_s = time.monotonic()
        topic = self.topics.action(agent)
        try:
            answer = decode_serialized(message, ActionMsg)
        except CodecError as error:
            if self.tap is not None:
                self.tap(topic, message)
            self._reject(topic, None, *undecodable(error))
            return
        if self.members.foreign(answer.run, f"an answer on {topic}"):
            return  # another deployment's: neither recorded nor counted here
        if self.tap is not None:
            self.tap(topic, message)
        if self._fallback is not None:
            self._fallback.heard_from(agent)
        episode, pending = self._episode, self._waiting.get(agent)
        if episode is not None and (answer.run, answer.episode, answer.seed) == episode.ledger.uid:
            episode.ledger.received[topic] += 1
        reason = answer_refusal(agent, answer, self.n_actions[agent], self._episode_count,
                                None if episode is None else episode.ledger.uid[1:],
                                0 if episode is None else episode.applied + len(self._waiting),
                                None if pending is None else pending.request,
                                () if episode is None else episode.by_fallback,
                                {waiting.request.k for waiting in self._waiting.values()})
        if reason is not None:
            self._reject(topic, agent, *reason)
            return
        assert episode is not None and pending is not None  # answer_refusal accepts only then
        episode.round_trips_ms.append((received_s - pending.last_sent_s) * 1e3)
        self.health.round_trip(episode.round_trips_ms[-1], received_s)
        self._apply(episode, pending, answer.action, answer.log_prob, answer.policy, FALLBACK_NONE)

    def _apply(self, episode: _Episode, pending: _Pending, action: int, log_prob: float, policy: str,
               fallback: str) -> None:
        """Apply the pending decision's action, publish it and move on."""
        request = pending.request
        del self._waiting[request.agent]
        self._cancel_due(pending)
        episode.applied += 1
        paced = episode.keeps_pace and self.sim.tick > 0  # (the four reset decisions come before sim time starts)
        if paced:
            self._run_on(episode)  # to the tick the answer came at, asking for the decisions reached meanwhile
        applied = DecisionAppliedMsg.trusted(  # values from the core and the validated answer
            run=self.config.run_id, episode=episode.ledger.episode, seed=episode.ledger.seed, k=request.k,
            agent=request.agent, conveyor=request.conveyor, frame=request.frame,
            applied_frame=self.sim.tick if paced else request.frame, action=action, log_prob=log_prob,
            global_state=pending.global_state, policy=policy, fallback=fallback)
        if paced:
            self.sim.decide(request.agent, action)
            self._capture_viz()
            self._publish_applied(episode, pending, applied)
            if not self._waiting:  # nothing owed any more: on to the next decision as any paced run goes
                self._run_on_timer.cancel()
                self._advance(self.sim.resume())
            return
        step = self.sim.step(action)
        self._capture_viz()
        if isinstance(step, DecisionRequest) and self._real_time_factor == 0:
            # the next request first: the decision-applied message is not on the round trip's critical path
            self._advance(step)
            self._publish_applied(episode, pending, applied)
        else:
            self._publish_applied(episode, pending, applied)
            self._advance(step)

    def _publish_applied(self, episode: _Episode, pending: _Pending, applied: DecisionAppliedMsg) -> None:
        payload = self._publish(self._applied_pub, self.topics.applied, applied)
        if episode.trace is not None:
            episode.trace.decision(pending.sent, payload)

    def _reject(self, topic: str, agent: AgentId | None, reason: str, explanation: str) -> None:
        episode = self._episode
        if reason == DUPLICATE:
            if episode is not None:
                episode.ledger.duplicates += 1
            self.get_logger().warn(f"{topic}: duplicate answer ignored: {explanation}")
            return
        if episode is not None:
            episode.ledger.rejected[reason] += 1
        self.get_logger().error(f"{topic}: answer rejected ({reason}): {explanation}")
        pending = None if agent is None else self._waiting.get(agent)
        if self._fallback is not None and pending is not None and reason in _PENDING_DECISION_REFUSALS:
            self._answer_by_fallback(pending, REJECTED)

    # ---- fallback ------------------------------------------------------------------------------------------

    def _on_due(self, pending: _Pending) -> None:
        """The deadline of `pending` (or, for a lost agent, at once): the fallback answers it if it still waits."""
        self._cancel_due(pending)
        if self._waiting.get(pending.request.agent) is pending and self._fallback is not None:
            if self.config.ended_agents_path:  # an agent's node that ended for good is lost at once
                self._fallback.ended |= {AgentId(AGENT_NAMES.index(name)) for name in
                                         read_ended_agents(Path(self.config.ended_agents_path)) if name in AGENT_NAMES}
            self._answer_by_fallback(pending, self._fallback.missed(pending.request.agent, time.monotonic()))

    def _cancel_due(self, pending: _Pending) -> None:
        if pending.due_timer is not None:
            pending.due_timer.cancel()
            self.destroy_timer(pending.due_timer)
            pending.due_timer = None

    def _answer_by_fallback(self, pending: _Pending, reason: str) -> None:
        """The simulator answers the pending decision itself with the agent's fallback policy (compiled core)."""
        episode, guard = self._episode, self._fallback
        assert episode is not None and guard is not None
        request = pending.request
        policy = guard.policy(request.agent)
        guard.answered(request.agent, reason)
        episode.ledger.fallback(request.agent, reason)
        episode.by_fallback.add(request.k)
        self.get_logger().warn(f"{self.topics.request(request.agent)}: decision {request.k} (tick {request.frame}) "
                               f"answered by the fallback {policy} ({reason})")
        action = pending.fallback_action if episode.keeps_pace else self.sim.builtin_action(policy)
        self._apply(episode, pending, action, 0.0, policy, reason)

    def _start_run_on(self) -> None:
        if self._run_on_timer is None:
            self._run_on_timer = self.create_timer(_RUN_ON_PERIOD_S, self._on_run_on, clock=self._steady)
        elif self._run_on_timer.is_canceled():
            self._run_on_timer.reset()

    def _on_run_on(self) -> None:
        episode = self._episode
        if episode is None or not self._waiting:
            self._run_on_timer.cancel()
        elif self._real_time_factor > 0 and self.sim.tick > 0:
            self._run_on(episode)

    def _run_on(self, episode: _Episode) -> None:
        """While decisions are owed (keeps_pace), move the world on to the tick the wall clock has reached, each
        owing unit waiting (Simulator.run_until); a decision reached on the way is asked for at its tick."""
        while self._real_time_factor > 0:
            last_tick = paced_tick(episode.started_s, self._real_time_factor, time.monotonic())
            if last_tick <= self.sim.tick:
                return
            step = self.sim.run_until(last_tick)
            self._capture_viz()
            if isinstance(step, EpisodeEnd):  # never while a decision is owed: its unit's work remains
                raise RuntimeError(f"episode ended at tick {step.t_end} with decisions owed: {self.sim.deferred()}")
            self._clock_to(episode, self.sim.tick if step is not None else last_tick)
            if step is None:
                return
            self._ask(step)

    def _clock_to(self, episode: _Episode, tick: int) -> None:
        while episode.clock_tick < tick:
            self._publish_clock(episode, next_clock_tick(episode.clock_tick, tick))

    def _on_watchdog(self) -> None:
        now = time.monotonic()
        if self._episode is None and (self._episode_count == 0 or self._seeds):
            if self._ready():
                self._maybe_start()  # the wait for a recorder ends with time, or when it leaves: no message tells
            elif (self._episode_count == 0 and now > self._announce_deadline_s
                  and self._handshake.recorder_wait_s is None):
                self._fail(EXIT_AGENTS_MISSING, self._handshake.missing_message(self.config.announce_timeout_s))
            return
        for pending in list(self._waiting.values()):
            if self._fallback is None and now - pending.first_sent_s > self.config.agent_lost_timeout_s:
                name = AGENT_NAMES[pending.request.agent]
                self._fail(EXIT_AGENT_LOST, f"no valid answer from {name} for decision {pending.request.k} within "
                                            f"{self.config.agent_lost_timeout_s} s ({pending.attempt} re-sends): "
                                            "giving up")
            elif now - pending.last_sent_s > self.config.answer_timeout_s:
                self.get_logger().warn(f"{self.topics.request(pending.request.agent)}: no answer for decision "
                                       f"{pending.request.k} after {self.config.answer_timeout_s} s: sending it "
                                       "again")
                self._send_request(pending, resend=True)

    def _health_status(self) -> UnitStatus:
        now, episode = time.monotonic(), self._episode
        pending = min(self._waiting.values(), key=lambda waiting: waiting.first_sent_s, default=None)
        return self.health.status(now, None if episode is None else (episode.ledger, episode.applied),
                                  {AGENT_NAMES[a]: self._policies[a].policy for a in AgentId if a in self._policies},
                                  None if pending is None else (pending.request.agent, pending.request.k,
                                                                now - pending.first_sent_s))

    def _fail(self, code: int, message: str) -> None:
        self.get_logger().fatal(message)
        if self._episode is not None and self._episode.trace is not None:
            self._episode.trace.discard()
        if not self.finished.done():
            self.finished.set_result(code)

    def _end_episode(self, episode: _Episode, end: EpisodeEnd) -> None:
        now = time.monotonic()
        wall_s = now - episode.started_s
        ledger = episode.ledger
        self.health.episode_ended(ledger, episode.applied)
        message = ledger.end_message(end)
        result = episode_result(end, ledger, wall_s, time.process_time() - episode.cpu_started_s,
                                self._first_request_s, now, episode.round_trips_ms)
        latency = result["round_trip_ms"]
        report = functools.partial(self._report, result, (
            f"episode {episode.ledger.episode} seed {end.seed}: makespan {end.makespan_s:.1f} s (t_end {end.t_end}), "
            f"{end.n_decisions} decisions, wall {wall_s:.3f} s, round trip p50 {latency.get('p50', math.nan):.3f} "
            f"ms p99 {latency.get('p99', math.nan):.3f} ms, rejected {sum(ledger.rejected.values())}, duplicates "
            f"{ledger.duplicates}, re-sent {ledger.resent}, fallbacks {sum(ledger.fallbacks.values())}"))
        if self.when_recorded is not None:
            self.when_recorded((message.run, message.episode, message.seed), report)
        self._send(self._end_pub, self.topics.episode_end, encode_serialized(message), counted=True)
        if episode.trace is not None:
            episode.trace.end(end)
        if self.when_recorded is None:
            report()
        self._episode = None
        if self._snapshots is not None:
            self._snapshots.episodes_seen(self._episode_count)
        if episode.request_id is not None:
            self._requests[episode.request_id][0] -= 1
            if not self._requests[episode.request_id][0]:
                self._request_done(episode.request_id)
        if self._seeds:
            self._start_episode(*self._seeds.popleft())
        elif not self.config.serve and not self.finished.done():
            self.finished.set_result(0)


    def _report(self, result: dict[str, Any], line: str) -> None:
        """An ended episode's result: a line of the results file (what launch.sh prints) and of the log."""
        if self._results is not None:
            append_result(self._results, result)
        self.get_logger().info(line)

    def _request_done(self, request_id: int) -> None:
        _, episodes = self._requests.pop(request_id)
        self._done_requests.append(request_id)
        bag = self.on_request_done(request_id) if self.on_request_done is not None else RunEpisodesDoneMsg.NO_BAG
        self.get_logger().info(f"{self.topics.run_episodes}: request {request_id} done (bag {bag})")
        # not through the tap: a recorder takes it from DDS, in the bag after the request's own
        self._done_pub.publish(encode_serialized(RunEpisodesDoneMsg(
            run=self.config.run_id, request_id=request_id, episodes=episodes, bag=bag)))


def main(argv: list[str] | None = None) -> int:
    """Run the node until its episodes are done (or SIGINT/SIGTERM); returns the exit code."""
    return run_node("aope_sim_node", argv, lambda args: SimNode(), SimNode.run, lambda node: node.members.linger())


if __name__ == "__main__":
    end_process(main())

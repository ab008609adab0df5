"""The stamp rule of our bags and the /clock schedule (no ROS import).

Every message of a bag has log_time = publish_time = stamps_ns(the sim tick at which the simulator sent it): the
/clock time it had published then (episode-relative sim time; aope_interfaces_py.agents.tick_to_ns). Which tick a
topic's messages get is its kind's (aope_interfaces_py.topics.TopicKind.stamp): a decision's tick for requests,
answers and applied decisions (decision_ticks), 0 for an episode start, t_end for its end, the value of a /clock,
header.stamp for a message that has one, and the last /clock for the rest. The recorder stamps message by message
(DecisionStamper, in the compiled core), the headless collector whole columns at once (decision_ticks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.agents import CLOCK_PERIOD_TICKS, N_RESET_DECISIONS, AgentId, tick_to_ns
from aope_interfaces_py.wire_layout import MAX_LAYOUTS, LayoutCache, clock_block
from aope_sim_node.recording.wire_blocks import validated_first
from aope_sim_node.sim import compiled

__all__ = [
    "DecisionStamper",
    "StampedMessages",
    "clock_ticks",
    "decision_ticks",
    "encode_clocks",
    "episode_clock_ticks",
    "stamps_ns",
    "ticks_of",
]

_NS_PER_TICK = tick_to_ns(1)


def stamps_ns(ticks: np.ndarray, unstamped_ns: int = 0) -> np.ndarray:
    """The one stamp rule of our bags: log_time = publish_time = tick_to_ns(the sim tick at publication), uint64 ns;
    a tick < 0 (a message no tick is known of) gets `unstamped_ns`, the last /clock recorded."""
    ticks = np.asarray(ticks, dtype=np.int64)
    return np.where(ticks >= 0, ticks * _NS_PER_TICK, unstamped_ns).astype(np.uint64)


def ticks_of(stamps: np.ndarray) -> np.ndarray:
    """The sim ticks of stamps in ns (int64; the inverse of stamps_ns), e.g. of /clock messages (stamp_ns_of)."""
    return np.asarray(stamps, dtype=np.int64) // _NS_PER_TICK


def decision_ticks(agents: np.ndarray, ks: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """The physical sim tick at which each decision is asked and answered: its frame, except the four reset
    decisions of FR (k 0..3, frames 0..3) which happen while the physical time is still 0 (§1)."""
    ticks = np.asarray(frames, dtype=np.int64).copy()
    ticks[(np.asarray(agents) == AgentId.FR) & (np.asarray(ks) < N_RESET_DECISIONS)] = 0
    return ticks


@dataclass(frozen=True)
class StampedMessages:
    """What DecisionStamper.stamp gives for a list of messages (n of them)."""

    ticks: np.ndarray
    """int64 [n] the decision's sim tick, −1 for a message not stamped"""
    unstamped: list[int]
    """the messages that are not a request, answer or applied decision of this wire version, left to the caller"""
    blocks: list[tuple[np.ndarray, np.ndarray]]
    """(payloads uint8 [c, size], their indices into the messages) per message size, in order of appearance"""
    uid_runs: list[tuple[tuple[int, int, int], int]]
    """((run, episode, seed), count) per run of consecutive stamped messages of one episode"""


_STAMPED_KINDS = (codec.DecisionRequestMsg, codec.ActionMsg, codec.DecisionAppliedMsg)
"""The message kinds stamped with their decision's tick, in the order of the core's kind codes (0, 1, 2)"""
_FIELDS_READ = ("run", "episode", "seed", "k", "agent", "frame")
"""What the core reads of them (an answer's agent and frame aside: its tick is its request's)"""


def _columns(cls: type[codec.WireMessage]) -> dict[str, int]:
    """Where the fields the core reads lie in the data of every layout of `cls` (codec.head_columns)."""
    columns = codec.head_columns(cls)
    return {"wire_version": 0, **{name: columns[name] for name in _FIELDS_READ if name in columns}}


class DecisionStamper:
    """decision_ticks for the recorder, message by message, in the compiled core (GIL released): each request,
    answer and applied decision gets its episode uid and its decision's tick — an answer the tick of its request,
    pending or recently applied (a standalone recorder may take the simulator's decision_applied before the agent's
    answer; −1 for an answer to a request it never saw) — and each list of messages comes back as
    one uint8 block per message size. Layouts are learnt through a LayoutCache: the first message of each is
    validated by the codec. One thread at a time (the recorder's): the core keeps the pending requests."""

    def __init__(self, layouts: LayoutCache) -> None:
        self._core = compiled.DecisionStamper(int(AgentId.FR), N_RESET_DECISIONS, float(codec.WIRE_VERSION),
                                           {code: _columns(cls) for code, cls in enumerate(_STAMPED_KINDS)})
        self._layouts = layouts
        self._registered: set[bytes] = set()
        """the prefixes of the layouts registered in the core"""

    def stamp(self, messages: list[bytes], learn: bool = True) -> StampedMessages:
        """Stamp the messages; `learn`: learn the layouts of those that match none first (False for a topic
        that carries no decisions, such as /clock)."""
        ticks, unstamped, blocks, uid_runs = self._core.stamp(messages, not learn)
        if ticks is None:  # layouts not seen yet: learn them, then stamp
            self._learn(messages, unstamped.tolist())
            ticks, unstamped, blocks, uid_runs = self._core.stamp(messages, True)
        return StampedMessages(ticks, unstamped.tolist(), blocks, uid_runs)

    def _learn(self, messages: list[bytes], rows: list[int]) -> None:
        kinds = {cls.KIND: code for code, cls in enumerate(_STAMPED_KINDS)}
        for row in rows:
            data = messages[row]
            try:
                layout = self._layouts.layout(data)
                if layout.prefix in self._registered:
                    continue
                validated_first(self._layouts, layout, layout.values(data))
                kind = kinds.get(layout.text("msg"))
            except codec.CodecError:
                continue  # malformed: left to the caller
            if kind is None:
                continue
            if len(self._registered) >= MAX_LAYOUTS:  # ever-changing labels: start over
                self._core.clear_layouts()
                self._registered.clear()
            self._core.add_layout(len(data), layout.prefix, layout.prefix_words[1].tobytes(), kind)
            self._registered.add(layout.prefix)


def clock_ticks(targets: np.ndarray) -> np.ndarray:
    """The /clock values the simulator node publishes during one episode, given the physical ticks of its decisions
    in k order followed by t_end: each target once (even when the time did not move), and in between one clock per
    CLOCK_PERIOD_TICKS after the previous one while the target is more than that ahead."""
    return episode_clock_ticks(targets, np.zeros(1, np.int64))[0]


def episode_clock_ticks(targets: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """clock_ticks of several episodes at once: `targets` holds each episode's targets one episode after another,
    episode e from index starts[e] on (starts[0] = 0, increasing). Returns the clocks, episode after episode, and
    each episode's number of clocks."""
    targets = np.asarray(targets, dtype=np.int64)
    starts = np.asarray(starts, dtype=np.int64)
    if targets.size == 0:
        return targets, np.zeros(len(starts), np.int64)
    # counts[i]: the clocks from target i (exclusive) to target i + 1 (inclusive)
    counts = np.maximum(1, -(-np.diff(targets) // CLOCK_PERIOD_TICKS))
    counts[starts[1:] - 1] = 1  # into the next episode: its first target, once
    ends = np.cumsum(counts)
    within = np.arange(counts.sum()) - np.repeat(ends - counts, counts)
    values = np.repeat(targets[:-1], counts) + CLOCK_PERIOD_TICKS * (within + 1)
    values[ends - 1] = targets[1:]
    clocks = np.concatenate([targets[:1], values])
    first_clocks = np.concatenate([[0], ends])[starts]
    return clocks, np.diff(np.append(first_clocks, len(clocks)))


def encode_clocks(ticks: np.ndarray) -> np.ndarray:
    """CDR bytes of rosgraph_msgs/msg/Clock messages, one per tick: [n, 12] uint8."""
    return clock_block(stamps_ns(ticks))

"""The one AOPE wire format: our messages as labelled std_msgs/msg/Float64MultiArray (wire version 4).

No new message types can be generated here (no rosidl generator), so every AOPE message is a
`std_msgs/msg/Float64MultiArray` whose layout describes it; only `/clock` is a rosgraph_msgs/msg/Clock.
The nodes, the recorder, the headless collector and the dataset reader all use this module.

Layout rules (a recording explains itself with nothing but these rules):

- `layout.data_offset` is 0. Each `layout.dim[i]` is one field: `label` = field name, `size` = number of
  float64 values, `stride` = offset of the field's first value in `data`. Fields are contiguous and in order,
  so every stride equals the sum of the sizes before it and the sizes add up to `len(data)`.
- `dim[0]` is `("wire_version", 1, 0)` and `data[0]` is WIRE_VERSION. A decoder checks it before anything else.
- `dim[1]` is the zero-size text field `msg=<kind>` naming the message (one of MESSAGE_KINDS).
- Text fields are zero-size dims labelled `key=value` (the value is everything after the first `=`, may not be
  empty or contain a newline). Maps are flattened to `name.key` (numbers, size 1) or `name.key=value` (text).
- Integers are stored as exact float64 values (|v| ≤ 2**53). Every value must be finite: NaN or ±inf anywhere
  is an error (NonFiniteError).
- Masks are 0/1; rule features are sent row-major (n_actions × RULE_FEATURE_DIMS[agent]), only when the
  answering policy announced `needs_rule_features`. The request always carries the observation (a recording
  needs it for training); the actor input is rebuilt as observation ++ mask ++ [frame / FRAME_SCALE].

Every episode message carries the episode uid: `run` (the run id chosen by the launcher), `episode` (the
episode's ordinal in the run, so a seed repeated on demand stays distinct) and `seed`; decision messages also
carry k, agent, conveyor (PC: 0..2, else NO_CONVEYOR) and frame. Fields per kind, in wire order:

  decision_request  run episode seed k agent conveyor frame attempt observation mask [rule_features]
  action            run episode seed k agent action log_prob policy=
  decision_applied  run episode seed k agent conveyor frame applied_frame action log_prob global_state policy=
                    fallback=
  episode_start     run episode seed t_ofs n_ship n_type n_items n_orders orders= orders_sha256=
                    sim_version= backend= policies.FR= policies.PC= policies.PR1= policies.PR2=
  episode_end       run episode seed t_end makespan_s decisions.{FR,PC,PR1,PR2}
                    rejected.{malformed,unknown,stale,out_of_range,masked,nan} duplicates resent
                    published.<topic> (one per topic the simulator published on, this episode included)
                    received.<topic> (one per answer topic; absent in recordings made before it existed)
                    fallbacks.<AGENT>.<reason> (decisions the simulator answered itself, where there were any)
  policy_info       run agent change k_from obs_dim n_actions rule_feature_dim needs_actor_input
                    needs_rule_features n_ship n_type n_items policy= orders= orders_sha256=
                    [source.spec= source.path=] (a policy read from files; absent in recordings before it)
  run_episodes      request_id seeds
  run_episodes_done run request_id episodes bag=
  ready             pid role= node=
  node_info         run pid role= node= host=

`decision_applied.fallback` is `none` for an agent's answer, else why the simulator answered the decision itself
with its fallback policy (FALLBACK_REASONS: the answer missed the deadline, the agent is lost, or its answer was
rejected); such a decision's log_prob is 0 (no learner's). Versions 1 and 2 decode with `fallback=none`.
`decision_applied.applied_frame` is the tick the simulator applied the action at: `frame` in lockstep, later when sim
time ran on while the answer was late (--fallback in a paced run). Versions 1 to 3 decode with `applied_frame=frame`.
A `run_episodes` sender repeats its request until it is done (RunEpisodesMsg.REPEAT_S); the simulator runs each
request id once (a new request needs a new id). `run_episodes_done` is the simulator's word that the last of a request's episodes ended (`bag` = the closed bag
of the request with the composed recorder's split_requests, else `-`). `attempt` counts re-sends of one request (0 = first send); `change` counts an agent's policy announcements
(0 = the first), `k_from` is the first k the announced policy answers. `ready` is a latched announcement of
an auxiliary node (the recorder) that the simulator can be asked to wait for. `node_info` is the latched
announcement of a deployment's member (aope_interfaces_py.deployment): the run it belongs to and the process.

API: the message dataclasses validate on construction (CodecError). `encode(msg)` / `decode(ros_msg, Kind)` /
`decode_any(ros_msg)` work on Python Float64MultiArray objects; `encode_serialized(msg)` /
`decode_serialized(cdr, Kind | None)` on CDR bytes directly — what the nodes use (raw subscriptions and
`publish(bytes)`), since rclpy's conversion of message objects costs more than the rest of a decision; their
bytes are aope_interfaces_py.wire_layout's. `encode_clock(tick)` gives the CDR bytes of /clock. `layout_of(msg)` and
`values_of(msg)` give the dims and the data vector for writers that serialise many messages at once, and
`decode_layout(layout, values)` decodes one message of a block of them.
"""

from __future__ import annotations

import array
import functools
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any, ClassVar, TypeVar

import numpy as np

from aope_interfaces_py.agents import (
    AGENT_NAMES,
    FRAME_SCALE,
    NO_CONVEYOR,
    OBS_DIMS,
    RULE_FEATURE_DIMS,
    AgentId,
    tick_to_ns,
)
from aope_interfaces_py.ros_messages import with_type_support
from aope_interfaces_py.wire_layout import (
    CDR_LE_HEADER,
    MAX_LAYOUTS,
    ArrayLayout,
    CodecError,
    Dims,
    LayoutCache,
    clock_bytes,
)
from aope_interfaces_py.wire_layout import layout_of as cdr_layout

__all__ = [
    "MESSAGE_KINDS",
    "REJECT_REASONS",
    "READABLE_WIRE_VERSIONS",
    "WIRE_VERSION",
    "ActionMsg",
    "CDR_LE_HEADER",
    "CodecError",
    "DecisionAppliedMsg",
    "DecisionRequestMsg",
    "EpisodeEndMsg",
    "FALLBACK_NONE",
    "FALLBACK_REASONS",
    "EpisodeStartMsg",
    "NodeInfoMsg",
    "NonFiniteError",
    "PolicyInfoMsg",
    "ReadyMsg",
    "RunEpisodesDoneMsg",
    "RunEpisodesMsg",
    "WireMessage",
    "decode",
    "decode_any",
    "decode_layout",
    "decode_serialized",
    "encode",
    "encode_clock",
    "encode_serialized",
    "head_columns",
    "layout_of",
    "message_types",
    "values_of",
]

WIRE_VERSION = 4
"""Bumped on any change of fields or their meaning (2: the run id in policy_info, node_info; 3: the fallback of
decision_applied; 4: its applied_frame); decoders read the READABLE_WIRE_VERSIONS and refuse every other one. A count
map added as a message's last field (episode_end.received) keeps the version: where it is absent, it decodes as
empty."""

REJECT_REASONS: tuple[str, ...] = ("malformed", "unknown", "stale", "out_of_range", "masked", "nan")
"""Why the simulator refused an answer (counted per episode in episode_end.rejected; `stale`: for an earlier episode,
or for a decision the simulator's fallback policy answered already)."""
FALLBACK_NONE = "none"
"""decision_applied.fallback of an answer of the agent's own."""
FALLBACK_REASONS: tuple[str, ...] = ("deadline", "lost", "rejected")
"""Why the simulator answered a decision itself with its fallback policy: no valid answer by the decision deadline,
the agent lost (no answer for agent_lost_timeout_s), or the agent's answer was rejected."""

_MAX_EXACT_INT = 2**53
READABLE_WIRE_VERSIONS = (1, 2, 3, 4)
"""What decoders read: version 1 (recordings made before the run id joined policy_info) with run = 0, the run id
every deployment had then; versions 1 and 2 of decision_applied with fallback = FALLBACK_NONE, and versions 1 to 3
with applied_frame = frame (every decision was applied at its request's tick then); every other kind kept its
layout."""
_VERSION_LABEL = "wire_version"
_KIND_KEY = "msg"


class NonFiniteError(CodecError):
    """A NaN or infinite value where only finite values are allowed."""


class _Type(Enum):
    INT = "int"
    FLOAT = "float"
    ARRAY = "array"
    TEXT = "text"
    INT_MAP = "int map"
    TEXT_MAP = "text map"


@dataclass(frozen=True)
class _Field:
    name: str
    type: _Type
    optional: bool = False
    keys: tuple[str, ...] | None = None
    """Fixed keys of a map in wire order; None for a map with any keys (published.<topic>)."""


def _fixed_keys(keys: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """Field metadata of a map whose keys are fixed, in wire order (a map without it takes any keys)."""
    return {"keys": keys}


def _fail(kind: str, message: str) -> CodecError:
    return CodecError(f"{kind} message: {message}")


def _int_field(value: Any, kind: str, name: str, low: int | None = None, high: int | None = None) -> int:
    """Validate an integer field (a Python/numpy integer or an integral float) and return it as int."""
    if type(value) is float and value.is_integer():  # the decode path: exact integers as float64
        value = int(value)
    elif type(value) is not int:
        value = _integer_from(value, kind, name)
    if value > _MAX_EXACT_INT or value < -_MAX_EXACT_INT:
        raise _fail(kind, f"field '{name}' = {value} is beyond the exact float64 range ±2**53")
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = f"{'-inf' if low is None else low}..{'inf' if high is None else high}"
        raise _fail(kind, f"field '{name}' = {value} is outside {bounds}")
    return value


def _integer_from(value: Any, kind: str, name: str) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise _fail(kind, f"field '{name}' must be an integer, got {value!r}")
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            raise NonFiniteError(f"{kind} message: field '{name}' must be finite, got {value!r}")
        if value == int(value):
            return int(value)
    raise _fail(kind, f"field '{name}' must be an integer, got {value!r}")


def _float_field(value: Any, kind: str, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise _fail(kind, f"field '{name}' must be a number, got {value!r}") from None
    if not np.isfinite(number):
        raise NonFiniteError(f"{kind} message: field '{name}' must be finite, got {number!r}")
    return number


def _array_field(value: Any, kind: str, name: str, size: int | None = None) -> np.ndarray:
    array_value = np.asarray(value, dtype=np.float64)
    if array_value.ndim != 1:
        raise _fail(kind, f"field '{name}' must be a 1-d array, got shape {array_value.shape}")
    if size is not None and array_value.size != size:
        raise _fail(kind, f"field '{name}' must have {size} values, got {array_value.size}")
    if not np.isfinite(array_value).all():
        index = int(np.flatnonzero(~np.isfinite(array_value))[0])
        raise NonFiniteError(f"{kind} message: field '{name}'[{index}] must be finite, got {array_value[index]!r}")
    return array_value


def _mask_field(value: Any, kind: str) -> np.ndarray:
    mask = np.asarray(value)
    if mask.ndim != 1 or mask.size == 0:
        raise _fail(kind, f"field 'mask' must be a non-empty 1-d array, got shape {mask.shape}")
    # every non-zero entry is a 1 (two counts: the cheapest exact test of 0/1 values, NaN included)
    if np.count_nonzero(mask) != np.count_nonzero(mask == 1):
        if mask.dtype.kind == "f" and not np.isfinite(mask).all():
            raise NonFiniteError(f"{kind} message: field 'mask' must be finite 0/1 values")
        bad = mask[(mask != 0) & (mask != 1)][0].item()
        raise _fail(kind, f"field 'mask' must hold only 0 and 1, got {bad!r}")
    return mask if mask.dtype == np.int8 else mask.astype(np.int8)


def _flag_field(value: Any, kind: str, name: str) -> bool:
    """A yes/no field: True/False, or 0/1 as sent on the wire."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    return bool(_int_field(value, kind, name, 0, 1))


def _text_field(value: Any, kind: str, name: str) -> str:
    if not isinstance(value, str) or not value or "\n" in value:
        raise _fail(kind, f"text field '{name}' must be a non-empty single-line string, got {value!r}")
    return value


def _agent_field(value: Any, kind: str) -> AgentId:
    return AgentId(_int_field(value, kind, "agent", 0, len(AgentId) - 1))


def _conveyor_field(value: Any, kind: str, agent: AgentId) -> int:
    if agent == AgentId.PC:
        return _int_field(value, kind, "conveyor", 0, 2)
    return _int_field(value, kind, "conveyor", NO_CONVEYOR, NO_CONVEYOR)


def _count_map(value: Any, kind: str, name: str, keys: tuple[str, ...] | None) -> dict[str, int]:
    if not isinstance(value, dict):
        raise _fail(kind, f"field '{name}' must be a dict of counts, got {value!r}")
    if keys is not None and tuple(value) != keys:
        raise _fail(kind, f"field '{name}' must have the keys {list(keys)} in this order, got {list(value)}")
    for key in value:
        if not isinstance(key, str) or not key or "=" in key or "\n" in key:
            raise _fail(kind, f"field '{name}' has an invalid key {key!r}")
    return {key: _int_field(count, kind, f"{name}.{key}", 0) for key, count in value.items()}


class _Message:
    """Base of the wire messages: KIND is the `msg=` label; WIRE_FIELDS (derived from the dataclass fields, see
    _wire_fields) gives the wire order and types."""

    KIND: ClassVar[str]
    WIRE_FIELDS: ClassVar[tuple[_Field, ...]]

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)

    def __post_init__(self) -> None:
        """The plain rule, for messages of counts, ids and names only: every integer >= 0, every text one
        non-empty line. Messages with other fields or bounds check them in their own __post_init__."""
        for spec in self.WIRE_FIELDS:
            value = getattr(self, spec.name)
            if spec.type is _Type.INT:
                self._set(spec.name, _int_field(value, self.KIND, spec.name, 0))
            elif spec.type is _Type.TEXT:
                self._set(spec.name, _text_field(value, self.KIND, spec.name))
            else:
                raise TypeError(f"{type(self).__name__}.{spec.name}: a {spec.type.value} needs a check of its own")

    @classmethod
    def trusted(cls: type[M], **values: Any) -> M:
        """Build without validation, for values that come straight from the simulator or a policy on the
        decision path (agent as AgentId, masks int8, arrays float64); decoding always validates."""
        message = object.__new__(cls)
        message.__dict__.update(values)  # what object.__setattr__ per field does, in one call
        return message


@dataclass(frozen=True)
class _EpisodeMessage(_Message):
    """The episode uid that every episode message carries first."""

    run: int
    episode: int
    seed: int

    def _check_uid(self) -> None:
        kind = self.KIND
        self._set("run", _int_field(self.run, kind, "run", 0))
        self._set("episode", _int_field(self.episode, kind, "episode", 0))
        self._set("seed", _int_field(self.seed, kind, "seed"))


@dataclass(frozen=True)
class _DecisionMessage(_EpisodeMessage):
    """The decision a request or an applied decision is about: k, who decides (PC: which conveyor) and when."""

    k: int
    agent: AgentId
    conveyor: int
    frame: int

    def _check_decision(self) -> AgentId:
        kind = self.KIND
        self._check_uid()
        agent = _agent_field(self.agent, kind)
        self._set("agent", agent)
        self._set("k", _int_field(self.k, kind, "k", 0))
        self._set("conveyor", _conveyor_field(self.conveyor, kind, agent))
        self._set("frame", _int_field(self.frame, kind, "frame", 0))
        return agent


@dataclass(frozen=True)
class DecisionRequestMsg(_DecisionMessage):
    """The simulator asks one agent for the action of decision k (topic per agent: request)."""

    KIND: ClassVar[str] = "decision_request"

    attempt: int
    observation: np.ndarray = field(repr=False)
    mask: np.ndarray = field(repr=False)
    """int8 0/1, one entry per action."""
    rule_features: np.ndarray | None = field(default=None, repr=False)
    """float64 [n_actions, RULE_FEATURE_DIMS[agent]] or None when the policy does not need them."""

    def __post_init__(self) -> None:
        kind = self.KIND
        agent = self._check_decision()
        self._set("attempt", _int_field(self.attempt, kind, "attempt", 0))
        self._set("observation", _array_field(self.observation, kind, "observation", OBS_DIMS[agent]))
        mask = _mask_field(self.mask, kind)
        self._set("mask", mask)
        if self.rule_features is not None:
            columns = RULE_FEATURE_DIMS[agent]
            features = np.asarray(self.rule_features, dtype=np.float64)
            if features.size != mask.size * columns:
                raise _fail(kind, f"field 'rule_features' must have {mask.size}×{columns} values, got {features.size}")
            flat = _array_field(features.reshape(-1), kind, "rule_features")
            self._set("rule_features", flat.reshape(mask.size, columns))

    def actor_input(self) -> np.ndarray:
        """observation ++ mask ++ [frame / FRAME_SCALE], exactly as the simulator builds it (§14)."""
        return np.concatenate([self.observation, self.mask.astype(np.float64), [self.frame / FRAME_SCALE]])


@dataclass(frozen=True)
class ActionMsg(_EpisodeMessage):
    """An agent's answer to decision k (topic per agent: action)."""

    KIND: ClassVar[str] = "action"

    k: int
    agent: AgentId
    action: int
    log_prob: float
    policy: str

    def __post_init__(self) -> None:
        kind = self.KIND
        self._check_uid()
        self._set("agent", _agent_field(self.agent, kind))
        self._set("k", _int_field(self.k, kind, "k", 0))
        self._set("action", _int_field(self.action, kind, "action", 0))
        self._set("log_prob", _float_field(self.log_prob, kind, "log_prob"))
        self._set("policy", _text_field(self.policy, kind, "policy"))


@dataclass(frozen=True)
class DecisionAppliedMsg(_DecisionMessage):
    """What counted: the action the simulator applied to decision k, with the critic state before it."""

    KIND: ClassVar[str] = "decision_applied"

    applied_frame: int
    """The tick the simulator applied the action at (>= frame): frame in lockstep; later when sim time ran on while
    the answer was late (--fallback in a paced run), by the time the unit waited for it."""
    action: int
    log_prob: float
    global_state: np.ndarray = field(repr=False)
    policy: str
    fallback: str = FALLBACK_NONE
    """FALLBACK_NONE: the agent's answer; else why the simulator's fallback policy (`policy`) answered
    (FALLBACK_REASONS)."""

    def __post_init__(self) -> None:
        kind = self.KIND
        self._check_decision()
        self._set("applied_frame", _int_field(self.applied_frame, kind, "applied_frame", self.frame))
        self._set("action", _int_field(self.action, kind, "action", 0))
        self._set("log_prob", _float_field(self.log_prob, kind, "log_prob"))
        self._set("global_state", _array_field(self.global_state, kind, "global_state"))
        self._set("policy", _text_field(self.policy, kind, "policy"))
        if self.fallback not in (FALLBACK_NONE, *FALLBACK_REASONS):
            raise _fail(kind, f"field 'fallback' must be one of {[FALLBACK_NONE, *FALLBACK_REASONS]}, got "
                              f"{self.fallback!r}")


def _agent_text_map(value: Any, kind: str, name: str) -> dict[str, str]:
    if not isinstance(value, dict) or tuple(value) != AGENT_NAMES:
        raise _fail(kind, f"field '{name}' must map {list(AGENT_NAMES)} in this order, got {value!r}")
    return {key: _text_field(text, kind, f"{name}.{key}") for key, text in value.items()}


@dataclass(frozen=True)
class EpisodeStartMsg(_EpisodeMessage):
    """An episode begins: what it runs on (orders id and t_ofs), its seed, the policies and the simulator."""

    KIND: ClassVar[str] = "episode_start"

    t_ofs: float
    """Reward offset of the order set in ksec (AOPE_SPEC.md §15)."""
    n_ship: int
    n_type: int
    n_items: int
    n_orders: int
    orders: str
    orders_sha256: str
    sim_version: str
    backend: str
    policies: dict[str, str] = field(metadata=_fixed_keys(AGENT_NAMES))
    """Policy id per agent name, as announced when the episode started."""

    def __post_init__(self) -> None:
        kind = self.KIND
        self._check_uid()
        self._set("t_ofs", _float_field(self.t_ofs, kind, "t_ofs"))
        for name in ("n_ship", "n_type", "n_items", "n_orders"):
            self._set(name, _int_field(getattr(self, name), kind, name, 1))
        for name in ("orders", "orders_sha256", "sim_version", "backend"):
            self._set(name, _text_field(getattr(self, name), kind, name))
        self._set("policies", _agent_text_map(self.policies, kind, "policies"))


@dataclass(frozen=True)
class EpisodeEndMsg(_EpisodeMessage):
    """An episode ended: its makespan and what the simulator counted on the way."""

    KIND: ClassVar[str] = "episode_end"

    t_end: int
    makespan_s: float
    decisions: dict[str, int] = field(metadata=_fixed_keys(AGENT_NAMES))
    """Applied decisions per agent name (the four reset decisions of FR included)."""
    rejected: dict[str, int] = field(metadata=_fixed_keys(REJECT_REASONS))
    """Refused answers per reason (REJECT_REASONS)."""
    duplicates: int
    """Valid answers for a decision that had already been applied (e.g. to a re-sent request)."""
    resent: int
    """Requests sent again after a timeout."""
    published: dict[str, int]
    """Messages the simulator published per topic in this episode, this episode_end included."""
    received: dict[str, int] = field(default_factory=dict)
    """Answers the simulator received per answer topic that carried this episode's uid (accepted or not); empty in
    the recordings made before it was added (an absent map decodes as empty, so adding it kept the wire version)."""
    fallbacks: dict[str, int] = field(default_factory=dict)
    """Decisions the simulator answered with its fallback policy, per '<AGENT>.<reason>' (FALLBACK_REASONS), only
    those that occurred: empty without fallbacks (and in recordings before wire version 3)."""

    def __post_init__(self) -> None:
        kind = self.KIND
        self._check_uid()
        self._set("t_end", _int_field(self.t_end, kind, "t_end", 0))
        self._set("makespan_s", _float_field(self.makespan_s, kind, "makespan_s"))
        self._set("decisions", _count_map(self.decisions, kind, "decisions", AGENT_NAMES))
        self._set("rejected", _count_map(self.rejected, kind, "rejected", REJECT_REASONS))
        self._set("duplicates", _int_field(self.duplicates, kind, "duplicates", 0))
        self._set("resent", _int_field(self.resent, kind, "resent", 0))
        self._set("published", _count_map(self.published, kind, "published", None))
        self._set("received", _count_map(self.received, kind, "received", None))
        self._set("fallbacks", _count_map(self.fallbacks, kind, "fallbacks", None))
        for key in self.fallbacks:
            agent, _, reason = key.partition(".")
            if agent not in AGENT_NAMES or reason not in FALLBACK_REASONS:
                raise _fail(kind, f"field 'fallbacks' has the key {key!r}: keys are <agent>.<reason> with an agent "
                                  f"of {list(AGENT_NAMES)} and a reason of {list(FALLBACK_REASONS)}")

    def message_counts(self) -> dict[str, int]:
        """The episode's messages per topic that the simulator sent or received: what a complete recording of the
        episode holds (at least)."""
        return {**self.published, **self.received}


@dataclass(frozen=True)
class PolicyInfoMsg(_Message):
    """An agent announces the policy that answers its requests (latched; re-announced on every change)."""

    KIND: ClassVar[str] = "policy_info"

    run: int
    """The run id of the deployment the agent belongs to: only that run's simulator takes it."""
    agent: AgentId
    change: int
    k_from: int
    obs_dim: int
    n_actions: int
    rule_feature_dim: int
    needs_actor_input: bool
    needs_rule_features: bool
    n_ship: int
    n_type: int
    n_items: int
    policy: str
    orders: str
    orders_sha256: str
    source: dict[str, str] = field(default_factory=dict)
    """"spec" and "path" of a policy read from files (aope_agents.policies.policy.PolicySource), else empty"""

    def __post_init__(self) -> None:
        kind = self.KIND
        self._set("run", _int_field(self.run, kind, "run", 0))
        if set(self.source) - {"spec", "path"}:
            raise _fail(kind, f"field 'source' may hold 'spec' and 'path' only, got {sorted(self.source)}")
        self._set("source", {key: _text_field(value, kind, f"source.{key}") for key, value in self.source.items()})
        agent = _agent_field(self.agent, kind)
        self._set("agent", agent)
        self._set("change", _int_field(self.change, kind, "change", 0))
        self._set("k_from", _int_field(self.k_from, kind, "k_from", 0))
        self._set("obs_dim", _int_field(self.obs_dim, kind, "obs_dim", OBS_DIMS[agent], OBS_DIMS[agent]))
        self._set("n_actions", _int_field(self.n_actions, kind, "n_actions", 1))
        columns = RULE_FEATURE_DIMS[agent]
        self._set("rule_feature_dim", _int_field(self.rule_feature_dim, kind, "rule_feature_dim", columns, columns))
        for name in ("needs_actor_input", "needs_rule_features"):
            self._set(name, _flag_field(getattr(self, name), kind, name))
        for name in ("n_ship", "n_type", "n_items"):
            self._set(name, _int_field(getattr(self, name), kind, name, 1))
        for name in ("policy", "orders", "orders_sha256"):
            self._set(name, _text_field(getattr(self, name), kind, name))


@dataclass(frozen=True)
class RunEpisodesMsg(_Message):
    """Ask a serving simulator node to run one episode per seed, in this order."""

    KIND: ClassVar[str] = "run_episodes"
    REPEAT_S: ClassVar[float] = 1.0
    """A sender publishes its request again this often until it is done: the first copy can be lost to discovery
    (a writer can match the simulator's reader before that reader has matched the writer, and Fast DDS drops what a
    volatile reader gets from a writer it has not matched yet). The simulator runs a request id once."""
    DONE_IDS_KEPT: ClassVar[int] = 1024
    """The done request ids the simulator remembers, to know a repeat that was on the way as the request ended."""

    request_id: int
    seeds: tuple[int, ...]

    def __post_init__(self) -> None:
        kind = self.KIND
        self._set("request_id", _int_field(self.request_id, kind, "request_id", 0))
        seeds = np.asarray(self.seeds).reshape(-1).tolist()
        self._set("seeds", tuple(_int_field(seed, kind, "seeds[]") for seed in seeds))
        if not self.seeds:
            raise _fail(kind, "field 'seeds' must list at least one seed")


@dataclass(frozen=True)
class RunEpisodesDoneMsg(_Message):
    """A serving simulator node says that the last of a request's episodes ended (and its bag is closed)."""

    KIND: ClassVar[str] = "run_episodes_done"
    NO_BAG: ClassVar[str] = "-"

    run: int
    request_id: int
    episodes: int
    bag: str
    """the directory of the request's closed bag (recorded with split_requests), else NO_BAG"""


@dataclass(frozen=True)
class ReadyMsg(_Message):
    """An auxiliary node (e.g. the recorder) announces that it is subscribed and ready (latched)."""

    KIND: ClassVar[str] = "ready"

    pid: int
    role: str
    node: str


@dataclass(frozen=True)
class NodeInfoMsg(_Message):
    """A node announces that it belongs to the deployment of run `run` (latched, once)."""

    KIND: ClassVar[str] = "node_info"

    run: int
    pid: int
    role: str
    """'sim' or the agent's name (FR, PC, PR1, PR2): one node per role and run."""
    node: str
    host: str


WireMessage = (
    DecisionRequestMsg
    | ActionMsg
    | DecisionAppliedMsg
    | EpisodeStartMsg
    | EpisodeEndMsg
    | PolicyInfoMsg
    | RunEpisodesMsg
    | RunEpisodesDoneMsg
    | ReadyMsg
    | NodeInfoMsg
)
_CLASSES: dict[str, type[_Message]] = {
    cls.KIND: cls
    for cls in (
        DecisionRequestMsg,
        ActionMsg,
        DecisionAppliedMsg,
        EpisodeStartMsg,
        EpisodeEndMsg,
        PolicyInfoMsg,
        RunEpisodesMsg,
        RunEpisodesDoneMsg,
        ReadyMsg,
        NodeInfoMsg,
    )
}
MESSAGE_KINDS: tuple[str, ...] = tuple(_CLASSES)
"""The `msg=` labels of the wire version."""

M = TypeVar("M", bound=_Message)


def _flat_fields(message: _Message) -> list[tuple[str, Any]]:
    """(label, value) per wire dim: numbers and arrays carry values, text dims carry None."""
    items: list[tuple[str, Any]] = [(_VERSION_LABEL, WIRE_VERSION), (f"{_KIND_KEY}={message.KIND}", None)]
    for spec in message.WIRE_FIELDS:
        value = getattr(message, spec.name)
        if spec.type in (_Type.INT, _Type.FLOAT):
            items.append((spec.name, value))
        elif spec.type is _Type.ARRAY:
            if value is not None:
                items.append((spec.name, np.asarray(value, dtype=np.float64).reshape(-1)))
        elif spec.type is _Type.TEXT:
            items.append((f"{spec.name}={value}", None))
        elif spec.type is _Type.INT_MAP:
            items.extend((f"{spec.name}.{key}", count) for key, count in value.items())
        else:
            items.extend((f"{spec.name}.{key}={text}", None) for key, text in value.items())
    return items


def _wire_parts(message: _Message) -> tuple[Dims, np.ndarray]:
    flat = _flat_fields(message)
    dims = []
    offset = 0
    for label, value in flat:
        size = 0 if value is None else (value.size if isinstance(value, np.ndarray) else 1)
        dims.append((label, size, offset))
        offset += size
    data = np.empty(offset)
    for (_, value), (_, size, stride) in zip(flat, dims):
        if size == 1 and not isinstance(value, np.ndarray):
            data[stride] = value
        elif size:
            data[stride : stride + size] = value
    return tuple(dims), data


def layout_of(message: _Message) -> Dims:
    """The (label, size, stride) of every dim, as encode() writes them (for writers that serialise directly)."""
    return _wire_parts(message)[0]


def values_of(message: _Message) -> np.ndarray:
    """The float64 data vector encode() writes."""
    return _wire_parts(message)[1]


@functools.cache
def message_types() -> tuple[type, type, type]:
    """(Float64MultiArray, MultiArrayLayout, MultiArrayDimension) with their C type support loaded."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

    return with_type_support(Float64MultiArray), MultiArrayLayout, MultiArrayDimension

def _ros_layout(dims: Dims) -> Any:
    """A MultiArrayLayout per distinct dim list, built once and kept in the layout's memo: messages share it
    (nobody mutates a layout)."""
    memo = cdr_layout(dims).memo
    layout = memo.get("ros layout")
    if layout is None:
        _, MultiArrayLayout, MultiArrayDimension = message_types()
        layout = MultiArrayLayout(
            dim=[MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims],
            data_offset=0,
        )
        memo["ros layout"] = layout
    return layout


def encode(message: _Message) -> Any:
    """The std_msgs/msg/Float64MultiArray of a wire message."""
    Float64MultiArray = message_types()[0]
    dims, values = _wire_parts(message)
    ros_message = Float64MultiArray()
    ros_message.layout = _ros_layout(dims)
    data = array.array("d")
    data.frombytes(values.tobytes())
    ros_message.data = data
    return ros_message


@dataclass(frozen=True)
class _Array:
    """A Float64MultiArray taken apart: (label, size, stride) per dim, data_offset and the values."""

    entries: Dims
    data_offset: int
    data: np.ndarray

    @staticmethod
    def of(ros_message: Any) -> _Array:
        values = ros_message.data
        data = np.frombuffer(values, dtype=np.float64) if len(values) else np.zeros(0)
        return _Array(tuple((d.label, d.size, d.stride) for d in ros_message.layout.dim),
                      ros_message.layout.data_offset, data)


def _kind(array_message: _Array) -> str:
    entries, data = array_message.entries, array_message.data
    if len(entries) < 2 or data.size < 1:
        raise CodecError(f"not an AOPE message: {len(entries)} layout dims and {data.size} values")
    if entries[0] != (_VERSION_LABEL, 1, 0):
        raise CodecError(f"not an AOPE message: dim[0] must be ('{_VERSION_LABEL}', 1, 0), got {entries[0]}")
    version = float(data[0])
    if version not in READABLE_WIRE_VERSIONS:
        raise CodecError(f"wire-format version {version:g} is not supported: this build reads versions"
                         f" {', '.join(map(str, READABLE_WIRE_VERSIONS))}")
    label, size, _ = entries[1]
    key, sep, kind = label.partition("=")
    if key != _KIND_KEY or not sep or size != 0:
        raise CodecError(f"not an AOPE message: dim[1] must be the text field '{_KIND_KEY}=<kind>', got {label!r}")
    if kind not in _CLASSES:
        raise CodecError(f"unknown message kind {kind!r}: expected one of {', '.join(MESSAGE_KINDS)}")
    return kind


def _decode_array(array_message: _Array, expected: type[M] | None) -> Any:
    kind = _kind(array_message)
    if expected is not None and kind != expected.KIND:
        raise CodecError(f"expected a {expected.KIND} message, got {kind}")
    if array_message.data[0] != WIRE_VERSION:
        array_message = _from_older_version(array_message, kind)
    return _decode_kind(array_message, _CLASSES[kind])


def _from_older_version(array_message: _Array, kind: str) -> _Array:
    """A version-1, -2 or -3 message in the current layout (READABLE_WIRE_VERSIONS)."""
    version = array_message.data[0]
    upgraded = _Array(array_message.entries, array_message.data_offset, array_message.data.copy())
    upgraded.data[0] = WIRE_VERSION
    if kind == DecisionAppliedMsg.KIND:
        if version < 3:  # no fallback before version 3: every applied answer was the agent's
            upgraded = _Array((*upgraded.entries, (f"fallback={FALLBACK_NONE}", 0, upgraded.data.size)),
                              upgraded.data_offset, upgraded.data)
        # no sim time ran on for a late answer before version 4: each decision was applied at its request's tick
        return _with_number(upgraded, kind, "applied_frame", after="frame")
    if kind == PolicyInfoMsg.KIND and version == 1:  # run 0: the run id every deployment had then
        return _with_number(upgraded, kind, "run", after=f"{_KIND_KEY}={kind}", value=0.0)
    return upgraded


def _with_number(array_message: _Array, kind: str, label: str, after: str, value: float | None = None) -> _Array:
    """The message with the one-value field `label` inserted right after the dim `after` (the fields behind it move
    on by one value), holding `value`, or for None the value of `after`."""
    entries = array_message.entries
    position = next((i for i, entry in enumerate(entries) if entry[0] == after), None)
    if position is None:
        raise _fail(kind, f"a message of an older wire version has no field {after!r}: fields are "
                          f"{[entry[0] for entry in entries]}")
    _, size, stride = entries[position]
    moved = tuple((name, n, offset + 1) for name, n, offset in entries[position + 1 :])
    inserted = array_message.data[stride] if value is None else value
    return _Array((*entries[: position + 1], (label, 1, stride + size), *moved), array_message.data_offset,
                  np.insert(array_message.data, stride + size, inserted))


def decode(ros_message: Any, expected: type[M]) -> M:
    """Decode and validate a Float64MultiArray as the wire message `expected` (CodecError otherwise)."""
    return _decode_array(_Array.of(ros_message), expected)  # type: ignore[no-any-return]


def decode_any(ros_message: Any) -> WireMessage:
    """Decode a Float64MultiArray as whichever wire message its `msg=` label names."""
    return _decode_array(_Array.of(ros_message), None)  # type: ignore[no-any-return]


# Writing and reading the CDR bytes directly (aope_interfaces_py.wire_layout) saves rclpy's conversion to and from
# Python message objects, which costs more than the rest of a decision's handling (raw subscriptions and
# publish(bytes) take the bytes).


def encode_serialized(message: _Message) -> bytes:
    """The CDR bytes of encode(message), written directly (publish them with Publisher.publish(bytes))."""
    encoder = _FAST_ENCODERS.get(type(message))
    if encoder is not None:
        payload = encoder(message)
        if payload is not None:
            return payload
    dims, values = _wire_parts(message)
    return cdr_layout(dims).prefix + values.tobytes()


# Fast encoders for the decision path's kinds: the same bytes as the general path above, written as the layout's
# prefix (looked up by what decides the layout: the arrays' sizes and the text fields) + the leading numbers packed in
# wire order + the arrays' float64 bytes. They return None for anything unusual (the general path then writes it or
# fails).
_fast_layouts: dict[tuple[Any, ...], ArrayLayout] = {}
_PACK_ERRORS = (struct.error, TypeError, OverflowError)


def _head_names(cls: type[_Message]) -> tuple[str, ...]:
    """The numbers a kind's wire fields begin with (they sit at data[1], data[2], ... after the wire version)."""
    names = []
    for spec in cls.WIRE_FIELDS:
        if spec.type not in (_Type.INT, _Type.FLOAT):
            break
        names.append(spec.name)
    return tuple(names)


def head_columns(cls: type[_Message]) -> dict[str, int]:
    """The columns of the numbers a kind's wire fields begin with: the same in every layout of the kind (data[0] is
    the wire version, the `msg=` dim holds no value)."""
    return {name: column for column, name in enumerate(_head_names(cls), start=1)}


def _fast_encoder(cls: type[_Message]) -> Callable[[Any], bytes | None]:
    """The fast encoder of a kind whose fields after the leading numbers are arrays and texts (the decision path's
    kinds): the numbers packed at once, then the arrays' float64 bytes in wire order (a text holds no value).
    Written as the source of one plain function from the kind's WIRE_FIELDS (a loop over the fields cost as much as
    the rest of the encoding)."""
    names = _head_names(cls)
    rest = cls.WIRE_FIELDS[len(names) :]
    if any(spec.type not in (_Type.ARRAY, _Type.TEXT) for spec in rest):
        raise TypeError(f"{cls.__name__}: a {rest[0].type.value} after the leading numbers has no fast encoder")
    lines = ["def encode(message):", "    try:",
             f"        head = pack(WIRE_VERSION, {', '.join(f'message.{name}' for name in names)})",
             "    except PACK_ERRORS:", "        return None"]
    key, parts = ["cls"], ["head"]
    for spec in rest:
        lines.append(f"    {spec.name} = message.{spec.name}")
        if spec.type is _Type.TEXT:
            lines += [f"    if type({spec.name}) is not str:", "        return None"]
            key.append(spec.name)
            continue
        allowed = f"type({spec.name}) is not ndarray" + (f" and {spec.name} is not None" if spec.optional else "")
        lines += [f"    if {allowed}:", "        return None"]
        if spec.optional:
            key.append(f"None if {spec.name} is None else {spec.name}.size")
            parts.append(f"b'' if {spec.name} is None else {spec.name}.astype(float64, copy=False).tobytes()")
        else:
            key.append(f"{spec.name}.size")
            parts.append(f"{spec.name}.astype(float64, copy=False).tobytes()")
    lines += [f"    key = ({', '.join(key)},)", "    layout = layouts.get(key)", "    if layout is None:",
              "        layout = new_layout(message, key)", f"    return b''.join((layout.prefix, {', '.join(parts)}))"]
    namespace = {"pack": struct.Struct(f"<{1 + len(names)}d").pack, "WIRE_VERSION": WIRE_VERSION,
                 "PACK_ERRORS": _PACK_ERRORS, "cls": cls, "ndarray": np.ndarray, "float64": np.float64,
                 "layouts": _fast_layouts, "new_layout": _new_fast_layout}
    exec("\n".join(lines), namespace)  # noqa: S102 - our own source, from the field declarations
    return namespace["encode"]  # type: ignore[no-any-return]


def _new_fast_layout(message: _Message, key: tuple[Any, ...]) -> ArrayLayout:
    """The layout of a fast encoder's key not met before (the general path's dims)."""
    layout = cdr_layout(_wire_parts(message)[0])
    if len(_fast_layouts) >= MAX_LAYOUTS:
        _fast_layouts.clear()
    _fast_layouts[key] = layout
    return layout


def encode_clock(tick: int) -> bytes:
    """CDR bytes of the rosgraph_msgs/msg/Clock at a sim tick (stamp = tick_to_ns(tick)): header, sec, nanosec."""
    return clock_bytes(tick_to_ns(tick))


def _fast_builder(layout: ArrayLayout, expected: type[_Message] | None) -> Callable[[np.ndarray], Any] | None:
    """The fast builder when `layout` is a valid one of `expected` (any kind for None), else None; found once per
    layout and kept in its memo."""
    key = ("fast builder", expected)
    if key in layout.memo:
        return layout.memo[key]  # type: ignore[no-any-return]
    build = None
    entries = layout.dims
    if len(entries) >= 2 and entries[0] == (_VERSION_LABEL, 1, 0) and layout.data_offset == 0:
        label, sep, kind = entries[1][0].partition("=")
        cls = _CLASSES.get(kind) if label == _KIND_KEY and sep and entries[1][1] == 0 else None
        if cls is not None and expected in (None, cls):
            try:
                plan = _plan_of(cls, entries)
            except CodecError:
                plan = None
            if plan is not None and plan.n_values == layout.n_values:
                build = plan.build
    layout.memo[key] = build
    return build


_layouts = LayoutCache()
"""The layouts of the messages decoded from bytes"""


def decode_serialized(data: bytes, expected: type[M] | None = None) -> Any:
    """Decode the CDR bytes of a Float64MultiArray (a raw subscription or a recording), as `expected` if given."""
    payload = bytes(data)
    layout = _layouts.find(payload)
    if layout is not None:
        # a known layout: when it is a valid one of the expected kind, left to check are the version, finiteness
        # and the values (the fast builder); anything else goes the full way, which names the problem
        build = _fast_builder(layout, expected)
        values = layout.values(payload)
        if build is not None and values[0] == WIRE_VERSION and np.isfinite(values).all():
            message = build(values)
            if message is not None:
                return message
    else:
        layout = _layouts.layout(payload, exact=False)
    return decode_layout(layout, layout.values(payload), expected)


def decode_layout(layout: ArrayLayout, values: np.ndarray, expected: type[M] | None = None) -> Any:
    """Decode one message of `layout` from its float64 data (e.g. a row of a block of such messages), as `expected`
    if given."""
    return _decode_array(_Array(layout.dims, layout.data_offset, np.ascontiguousarray(values, dtype=np.float64)),
                         expected)


@dataclass(frozen=True)
class _Slot:
    """Where one dataclass field sits in the data vector (or its text), for a known layout."""

    name: str
    type: _Type
    stride: int = 0
    size: int = 0
    text: str | None = None
    map_entries: tuple[tuple[str, Any], ...] = ()
    """(key, stride) for count maps, (key, text) for text maps."""


@dataclass(frozen=True)
class _Plan:
    """A layout checked once against the fields of a kind: where each field is, and a fast builder if any."""

    slots: tuple[_Slot, ...]
    n_values: int
    """Values the dims describe."""
    build: Callable[[np.ndarray], Any] | None
    """For the decision path's kinds: builds the message from finite values of the right count after checking
    what the layout leaves open (integers, ranges, the agent, 0/1 masks) with a few comparisons; returns None when
    anything is off, and the validating construction then raises its exact error."""


def _plan_of(cls: type[_Message], entries: Dims) -> _Plan:
    """The plan of a layout of `cls`, made once and kept in the layout's memo."""
    memo = cdr_layout(entries).memo
    plan = memo.get(cls)
    if plan is None:
        slots = _plan(cls, entries)
        builder = _FAST_BUILDERS.get(cls)
        plan = _Plan(slots, sum(size for _, size, _ in entries), None if builder is None else builder(slots))
        memo[cls] = plan
    return plan  # type: ignore[no-any-return]


def _decode_kind(array_message: _Array, cls: type[_Message]) -> _Message:
    kind = cls.KIND
    if array_message.data_offset != 0:
        raise _fail(kind, f"layout.data_offset must be 0, got {array_message.data_offset}")
    entries, data = array_message.entries, array_message.data
    plan = _plan_of(cls, entries)
    described = plan.n_values
    if data.size != described:
        raise _fail(kind, f"the dims describe {described} values but data holds {data.size}")
    if not np.isfinite(data).all():
        index = int(np.flatnonzero(~np.isfinite(data))[0])
        owner = next(label for label, size, stride in entries if stride <= index < stride + size)
        bad = float(data[index])
        raise NonFiniteError(f"{kind} message: field '{owner}' holds {bad!r}: only finite values are allowed")
    if plan.build is not None:
        message = plan.build(data)
        if message is not None:
            return message  # type: ignore[no-any-return]
    values: dict[str, Any] = {}
    scalars = data.tolist()
    for slot in plan.slots:
        if slot.type is _Type.ARRAY:
            values[slot.name] = None if slot.text is not None else data[slot.stride : slot.stride + slot.size]
        elif slot.type is _Type.TEXT:
            values[slot.name] = slot.text
        elif slot.type is _Type.INT_MAP:
            values[slot.name] = {key: scalars[stride] for key, stride in slot.map_entries}
        elif slot.type is _Type.TEXT_MAP:
            values[slot.name] = dict(slot.map_entries)
        else:
            values[slot.name] = scalars[slot.stride]
    return cls(**values)


# Fast builders. Every check of the validating construction that depends on the values is repeated here as a plain
# comparison on Python floats (the values are already known to be finite): integral (is_integer), inside the field's
# bounds and ±2**53, the agent fixed by the layout (each agent has its own observation length), the conveyor for
# that agent, a 0/1 mask. What the layout fixes (sizes, the text of text fields) is checked once per layout.
_MAX_EXACT_FLOAT = float(_MAX_EXACT_INT)
_BINARY = frozenset((0.0, 1.0))
_AGENT_VALUES = tuple(float(agent) for agent in AgentId)
_AGENTS = tuple(AgentId)


def _strides(slots: tuple[_Slot, ...], names: tuple[str, ...]) -> list[int]:
    by_name = {slot.name: slot for slot in slots}
    return [by_name[name].stride for name in names]


_REQUEST_CHECKED = ("run", "episode", "seed", "k", "agent", "conveyor", "frame", "attempt")
"""The numbers _request_builder checks: the head of DecisionRequestMsg's wire fields (checked at import)."""
_ACTION_CHECKED = ("run", "episode", "seed", "k", "agent", "action", "log_prob")
"""The numbers _action_builder checks: ActionMsg's head (checked at import)."""


def _request_builder(slots: tuple[_Slot, ...]) -> Callable[[np.ndarray], DecisionRequestMsg | None] | None:
    names = _REQUEST_CHECKED
    if _strides(slots, names) != list(range(1, 1 + len(names))):
        return None
    observation, mask, features = slots[len(names) :]
    agents = [agent for agent in AgentId if OBS_DIMS[agent] == observation.size]
    if len(agents) != 1 or mask.size == 0:
        return None  # the validating construction names the problem
    agent = agents[0]
    agent_value = float(agent)
    n_actions, columns = mask.size, RULE_FEATURE_DIMS[agent]
    with_features = features.text is None
    if with_features and features.size != n_actions * columns:
        return None
    conveyors = (0.0, 1.0, 2.0) if agent == AgentId.PC else (float(NO_CONVEYOR),)
    obs_from, obs_to = observation.stride, observation.stride + observation.size
    mask_from, mask_to = mask.stride, mask.stride + mask.size
    features_from, features_to = features.stride, features.stride + features.size
    top = _MAX_EXACT_FLOAT

    def build(data: np.ndarray) -> DecisionRequestMsg | None:
        run, episode, seed, k, agent_v, conveyor, frame, attempt = data[1:9].tolist()
        if not (0.0 <= run <= top and 0.0 <= episode <= top and -top <= seed <= top and 0.0 <= k <= top
                and 0.0 <= frame <= top and 0.0 <= attempt <= top and agent_v == agent_value
                and conveyor in conveyors and run.is_integer() and episode.is_integer() and seed.is_integer()
                and k.is_integer() and frame.is_integer() and attempt.is_integer()):
            return None
        mask_values = data[mask_from:mask_to]
        if not _BINARY.issuperset(mask_values.tolist()):
            return None
        message = object.__new__(DecisionRequestMsg)
        message.__dict__.update(
            run=int(run), episode=int(episode), seed=int(seed), k=int(k), agent=agent, conveyor=int(conveyor),
            frame=int(frame), attempt=int(attempt), observation=data[obs_from:obs_to],
            mask=mask_values.astype(np.int8),
            rule_features=data[features_from:features_to].reshape(n_actions, columns) if with_features else None)
        return message

    return build


def _action_builder(slots: tuple[_Slot, ...]) -> Callable[[np.ndarray], ActionMsg | None] | None:
    names = _ACTION_CHECKED
    if _strides(slots, names) != list(range(1, 1 + len(names))):
        return None
    policy = slots[-1].text
    if not isinstance(policy, str) or not policy or "\n" in policy:
        return None
    top = _MAX_EXACT_FLOAT

    def build(data: np.ndarray) -> ActionMsg | None:
        run, episode, seed, k, agent, action, log_prob = data[1:8].tolist()
        if not (0.0 <= run <= top and 0.0 <= episode <= top and -top <= seed <= top and 0.0 <= k <= top
                and 0.0 <= action <= top and agent in _AGENT_VALUES and run.is_integer() and episode.is_integer()
                and seed.is_integer() and k.is_integer() and action.is_integer()):
            return None
        message = object.__new__(ActionMsg)
        message.__dict__.update(run=int(run), episode=int(episode), seed=int(seed), k=int(k),
                                agent=_AGENTS[int(agent)], action=int(action), log_prob=log_prob, policy=policy)
        return message

    return build


_FAST_BUILDERS: dict[type[_Message], Callable[[tuple[_Slot, ...]], Callable[[np.ndarray], Any] | None]] = {
    DecisionRequestMsg: _request_builder,
    ActionMsg: _action_builder,
}


def _plan(cls: type[_Message], entries: Dims) -> tuple[_Slot, ...]:
    """Check a layout against the fields of `cls` once and say where each field's values are."""
    kind = cls.KIND
    offset = 0
    for label, size, stride in entries:
        if stride != offset:
            raise _fail(kind, f"dim {label!r} has stride {stride}, expected offset {offset}")
        offset += size
    position = 2  # after wire_version and msg=

    def take(prefix: str, exact: bool) -> tuple[str, int, int] | None:
        nonlocal position
        if position < len(entries):
            entry = entries[position]
            if entry[0] == prefix if exact else entry[0].startswith(prefix):
                position += 1
                return entry
        return None

    def found() -> str:
        return repr(entries[position][0]) if position < len(entries) else "the end of the layout"

    slots = []
    for spec in cls.WIRE_FIELDS:
        if spec.type in (_Type.INT, _Type.FLOAT, _Type.ARRAY):
            entry = take(spec.name, exact=True)
            if entry is None:
                if not spec.optional:
                    raise _fail(kind, f"expected field '{spec.name}', found {found()}")
                slots.append(_Slot(spec.name, spec.type, text="absent"))
                continue
            if spec.type is not _Type.ARRAY and entry[1] != 1:
                raise _fail(kind, f"field '{spec.name}' must have size 1, got {entry[1]}")
            slots.append(_Slot(spec.name, spec.type, stride=entry[2], size=entry[1]))
        elif spec.type is _Type.TEXT:
            entry = take(f"{spec.name}=", exact=False)
            if entry is None or entry[1] != 0:
                raise _fail(kind, f"expected the text field '{spec.name}=…' of size 0, found {found()}")
            slots.append(_Slot(spec.name, spec.type, text=entry[0][len(spec.name) + 1 :]))
        else:
            map_entries = []
            while (entry := take(f"{spec.name}.", exact=False)) is not None:
                key_text = entry[0][len(spec.name) + 1 :]
                if spec.type is _Type.INT_MAP:
                    if entry[1] != 1:
                        raise _fail(kind, f"map entry {entry[0]!r} must have size 1, got {entry[1]}")
                    map_entries.append((key_text, entry[2]))
                else:
                    key, sep, text = key_text.partition("=")
                    if not sep or entry[1] != 0:
                        raise _fail(kind, f"map entry {entry[0]!r} must be a size-0 text field 'key=value'")
                    map_entries.append((key, text))
            keys = tuple(key for key, _ in map_entries)
            if spec.keys is not None and keys != spec.keys:
                raise _fail(kind, f"field '{spec.name}' must have the keys {list(spec.keys)}, got {list(keys)}")
            slots.append(_Slot(spec.name, spec.type, map_entries=tuple(map_entries)))
    if position != len(entries):
        raise _fail(kind, f"unexpected field {entries[position][0]!r} after the last field")
    return tuple(slots)


_WIRE_TYPES: dict[str, tuple[_Type, bool]] = {
    "int": (_Type.INT, False),
    "AgentId": (_Type.INT, False),
    "bool": (_Type.INT, False),
    "float": (_Type.FLOAT, False),
    "str": (_Type.TEXT, False),
    "np.ndarray": (_Type.ARRAY, False),
    "np.ndarray | None": (_Type.ARRAY, True),
    "tuple[int, ...]": (_Type.ARRAY, False),
    "dict[str, int]": (_Type.INT_MAP, False),
    "dict[str, str]": (_Type.TEXT_MAP, False),
}
"""Wire type (and whether the field may be absent) of each annotation a message field may have."""


def _wire_fields(cls: type[_Message]) -> tuple[_Field, ...]:
    """The dataclass fields are the wire fields, in wire order: the type follows from the annotation, a map's
    fixed keys from the field metadata (_fixed_keys)."""
    specs = []
    for spec in fields(cls):  # type: ignore[arg-type]
        annotation = spec.type if isinstance(spec.type, str) else getattr(spec.type, "__name__", str(spec.type))
        if annotation not in _WIRE_TYPES:
            raise TypeError(f"{cls.__name__}.{spec.name}: annotation {annotation!r} has no wire type")
        wire_type, optional = _WIRE_TYPES[annotation]
        specs.append(_Field(spec.name, wire_type, optional, spec.metadata.get("keys")))
    return tuple(specs)


for _cls in _CLASSES.values():
    _cls.WIRE_FIELDS = _wire_fields(_cls)
_FAST_ENCODERS: dict[type[_Message], Callable[[Any], bytes | None]] = {
    cls: _fast_encoder(cls) for cls in (DecisionRequestMsg, ActionMsg, DecisionAppliedMsg)}
for _cls, _checked in ((DecisionRequestMsg, _REQUEST_CHECKED), (ActionMsg, _ACTION_CHECKED)):
    if _head_names(_cls) != _checked:  # a new field: its fast builder must check it too
        raise TypeError(f"{_cls.__name__} begins with the numbers {_head_names(_cls)}; its fast builder checks "
                        f"{_checked}")

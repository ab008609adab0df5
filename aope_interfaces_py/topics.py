"""Every AOPE topic and node name (no code elsewhere writes one as a string literal; no ROS import).

One namespace per process under `/aope`: the agents publish and subscribe under `/aope/fr`, `/aope/pc`,
`/aope/pr1`, `/aope/pr2`, the simulator under `/aope/sim`, the recorder under `/aope/recorder`. An optional
instance namespace (e.g. `/cell2`) goes in front of all of them, `/clock` included, so that several
deployments can share one ROS domain.

    names = Topics("")            # or Topics("/cell2")
    names.request(AgentId.PC)     # '/aope/pc/request'
    names.clock                   # '/clock'
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import overload

from aope_interfaces_py.agents import AGENT_NAMES, AgentId

__all__ = [
    "AOPE_NAMESPACE",
    "CLOCK_TYPE",
    "DIAGNOSTIC_ARRAY_TYPE",
    "FLOAT64_MULTI_ARRAY_TYPE",
    "MARKER_ARRAY_TYPE",
    "RECORDER_NODE",
    "SIM_NODE",
    "TopicSpec",
    "Topics",
    "agent_node_name",
    "is_answer_topic",
    "is_clock_topic",
    "normalize_instance",
]

AOPE_NAMESPACE = "aope"
SIM_NODE = "sim"
"""Node name of the simulator (fully qualified: <instance>/aope/sim)."""
RECORDER_NODE = "recorder"

FLOAT64_MULTI_ARRAY_TYPE = "std_msgs/msg/Float64MultiArray"
"""The type of every AOPE message (aope_interfaces_py.codec gives the layouts); topics of other types are of the
kinds of aope_interfaces_py.topic_kinds, which says how each kind is stamped, checked and read."""
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
DIAGNOSTIC_ARRAY_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
MARKER_ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"

# leaf names
_REQUEST = "request"
_ACTION = "action"
_POLICY_INFO = "policy_info"
_APPLIED = "applied"
_EPISODE_START = "episode_start"
_EPISODE_END = "episode_end"
_RUN_EPISODES = "run_episodes"
_RUN_EPISODES_DONE = "run_episodes_done"
_READY = "ready"
_NODES = "nodes"
_CLOCK = "clock"
_MARKERS = "markers"
_STATUS = "status"
_DIAGNOSTICS = "diagnostics"

_INSTANCE_PATTERN = re.compile(r"^(/[A-Za-z][A-Za-z0-9_]*)*$")


def normalize_instance(instance: str) -> str:
    """'' or '/name[/name…]' (a leading slash is added, a trailing one removed); ValueError names a bad value."""
    text = instance.strip()
    if text and not text.startswith("/"):
        text = "/" + text
    text = text.rstrip("/")
    if not _INSTANCE_PATTERN.match(text):
        raise ValueError(
            f"instance namespace {instance!r} is not valid: expected '' or '/name' with names of letters, digits "
            "and '_' starting with a letter"
        )
    return text


def agent_node_name(agent: AgentId) -> str:
    """'fr', 'pc', 'pr1', 'pr2': the agent node's name and the last part of its topic namespace."""
    return AGENT_NAMES[agent].lower()


def is_answer_topic(name: str) -> bool:
    """Whether `name` is an agent's answers topic (Topics.action) of any instance namespace."""
    return any(name.endswith(f"/{AOPE_NAMESPACE}/{agent_node_name(agent)}/{_ACTION}") for agent in AgentId)


def is_clock_topic(name: str) -> bool:
    """Whether `name` is the /clock topic (Topics.clock) of any instance namespace."""
    return name.endswith(f"/{_CLOCK}")


@dataclass(frozen=True)
class TopicSpec:
    """A topic as the recorder and tools see it: full name, ROS type, QoS profile name (aope_interfaces_py.qos)."""

    name: str
    type_name: str
    qos: str


class _SimTopic:
    """A Topics attribute that names a topic of the simulator's namespace: <instance>/aope/sim/<leaf>."""

    def __init__(self, leaf: str, doc: str | None = None) -> None:
        self.leaf = leaf
        self.__doc__ = doc

    @overload
    def __get__(self, topics: None, owner: type) -> _SimTopic: ...
    @overload
    def __get__(self, topics: Topics, owner: type) -> str: ...
    def __get__(self, topics: Topics | None, owner: type) -> _SimTopic | str:
        return self if topics is None else f"{topics.node_namespace}/{SIM_NODE}/{self.leaf}"


@dataclass(frozen=True)
class Topics:
    """All topic names of one deployment."""

    instance: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "instance", normalize_instance(self.instance))

    @property
    def node_namespace(self) -> str:
        """Namespace of every AOPE node: <instance>/aope."""
        return f"{self.instance}/{AOPE_NAMESPACE}"

    def _agent_topic(self, agent: AgentId, leaf: str) -> str:
        return f"{self.node_namespace}/{agent_node_name(agent)}/{leaf}"

    def request(self, agent: AgentId) -> str:
        """Decision requests for one agent (simulator → agent)."""
        return self._agent_topic(agent, _REQUEST)

    def action(self, agent: AgentId) -> str:
        """The agent's answers (agent → simulator)."""
        return self._agent_topic(agent, _ACTION)

    def policy_info(self, agent: AgentId) -> str:
        """The agent's latched policy announcement."""
        return self._agent_topic(agent, _POLICY_INFO)

    applied = _SimTopic(_APPLIED)
    episode_start = _SimTopic(_EPISODE_START)
    episode_end = _SimTopic(_EPISODE_END)
    run_episodes = _SimTopic(_RUN_EPISODES, "Episode requests (a list of seeds) to a serving simulator node.")
    run_episodes_done = _SimTopic(_RUN_EPISODES_DONE, "The serving simulator node's word that a request's episodes"
                                                      " all ended (and their bag is closed).")
    markers = _SimTopic(_MARKERS, "The warehouse as visualization_msgs/MarkerArray, with viz_hz > 0: only the markers "
                                  "that changed (aope_sim_node.viz.feed).")
    status = _SimTopic(_STATUS, "Each unit's status as diagnostic_msgs/DiagnosticArray, with viz_hz > 0, whenever "
                                "one changes (aope_sim_node.viz.units).")

    @property
    def recorder_ready(self) -> str:
        return f"{self.node_namespace}/{RECORDER_NODE}/{_READY}"

    @property
    def nodes(self) -> str:
        """The members' announcements (codec.NodeInfoMsg); not in all(): they name processes, so a recording,
        which must be the same for every run of the same episodes, leaves them out."""
        return f"{self.node_namespace}/{_NODES}"

    @property
    def clock(self) -> str:
        return f"{self.instance}/{_CLOCK}"

    @property
    def diagnostics(self) -> str:
        """Every node's health (diagnostic_msgs/DiagnosticArray, aope_interfaces_py.health), once a second:
        <instance>/diagnostics, as /clock."""
        return f"{self.instance}/{_DIAGNOSTICS}"

    def per_episode(self) -> tuple[str, ...]:
        """The topics of an episode's messages, which the simulator publishes or receives: requests, answers,
        applied decisions, episode starts and ends, and /clock."""
        return (*(self.request(a) for a in AgentId), *(self.action(a) for a in AgentId), self.applied,
                self.episode_start, self.episode_end, self.clock)

    def all(self) -> tuple[TopicSpec, ...]:
        """Every topic of the deployment with its type and QoS profile name, agents in AgentId order."""
        specs = []
        for agent in AgentId:
            specs.append(TopicSpec(self.request(agent), FLOAT64_MULTI_ARRAY_TYPE, "decision"))
            specs.append(TopicSpec(self.action(agent), FLOAT64_MULTI_ARRAY_TYPE, "decision"))
            specs.append(TopicSpec(self.policy_info(agent), FLOAT64_MULTI_ARRAY_TYPE, "latched"))
        specs.append(TopicSpec(self.applied, FLOAT64_MULTI_ARRAY_TYPE, "episode"))
        specs.append(TopicSpec(self.episode_start, FLOAT64_MULTI_ARRAY_TYPE, "episode"))
        specs.append(TopicSpec(self.episode_end, FLOAT64_MULTI_ARRAY_TYPE, "episode"))
        specs.append(TopicSpec(self.run_episodes, FLOAT64_MULTI_ARRAY_TYPE, "command"))
        specs.append(TopicSpec(self.run_episodes_done, FLOAT64_MULTI_ARRAY_TYPE, "command"))
        specs.append(TopicSpec(self.recorder_ready, FLOAT64_MULTI_ARRAY_TYPE, "latched"))
        specs.append(TopicSpec(self.clock, CLOCK_TYPE, "clock"))
        specs.append(TopicSpec(self.markers, MARKER_ARRAY_TYPE, "viz"))
        specs.append(TopicSpec(self.status, DIAGNOSTIC_ARRAY_TYPE, "viz"))
        specs.append(TopicSpec(self.diagnostics, DIAGNOSTIC_ARRAY_TYPE, "diagnostics"))
        return tuple(specs)

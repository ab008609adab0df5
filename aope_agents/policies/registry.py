"""One registry: a policy spec string → the policy of each agent.

Spec grammar (whitespace around parts is ignored):

    joint spec  := AGENT_SPEC                          the same policy kind for all four agents
                 | F<i>-P<j>-R<k>-S<l>                 four rules, e.g. 'F3-P7-R4-S2'
                 | ROLE=AGENT_SPEC(,ROLE=AGENT_SPEC)*  ROLE in fr, pc, pr1, pr2, default; all four agents
                                                       named, or the rest taken from default=
    AGENT_SPEC  := random | random:N | first-valid | last-valid | replay:FILE | F<i> | P<j> | R<k> | S<l>
                 | ckpt:PATH[@best|@iter=N][:greedy] | authors:DIR[:greedy]
                 | onnx:DIR[:greedy]                   exported ONNX files (aope_agents.learned.onnx_file)
                 | FRAMEWORK[:greedy]                  a bundled policy, FRAMEWORK as in aope_agents.learned.frameworks

A joint spec is per agent when an '=' comes before any ':', so 'ckpt:RUN@iter=25' is one agent spec.
resolve(spec, orders) takes the order set in use: learned kinds pick their bundled weights by it and refuse
weights made for other order data before anything runs (the other kinds ignore it).

A policy kind is one entry of _KINDS (the learned kinds: aope_agents.learned.policy.LEARNED_KINDS, merged in):
its builder receives the text after the colon (None without one) and the order set (or None), and returns a
factory that makes the policy of a given agent.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

from aope_agents.learned.onnx_file import ONNX_KIND, onnx_policy_kind
from aope_agents.learned.policy import LEARNED_KINDS
from aope_agents.policies.basic import FirstValidPolicy, LastValidPolicy, RandomPolicy
from aope_agents.policies.errors import PolicySpecError, ReplayTraceError
from aope_agents.policies.policy import Policy, PolicySource
from aope_agents.policies.replay import ReplayPolicy
from aope_agents.policies.rules import RULE_LETTERS, RulePolicy, parse_rule
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.traces import TraceFormatError, read_trace
from aope_interfaces_py.agents import AGENT_NAMES, AgentId

__all__ = [
    "AgentPolicyFactory",
    "JointPolicy",
    "PolicyKindBuilder",
    "provenance",
    "resolve",
    "resolve_agent",
    "source_of",
]

AgentPolicyFactory = Callable[[AgentId], Policy]
"""Makes the policy of one agent (raises PolicySpecError when the spec cannot serve that agent)."""

PolicyKindBuilder = Callable[[str | None, OrderSet | None], AgentPolicyFactory]
"""Parses the argument after 'KIND:' (None when there is no colon) once, for the order set in use (None when the
caller has none), and returns the per-agent factory."""

_BUILTIN_TYPES = (FirstValidPolicy, LastValidPolicy, RandomPolicy, RulePolicy)
"""Policies the compiled core also implements (aope_sim_node/src/policies.hpp)."""

_ROLE_NAMES = {name.lower(): AgentId[name] for name in AGENT_NAMES}
_DEFAULT_ROLE = "default"
_RULE_COMBINATION = re.compile(r"F\d+-P\d+-R\d+-S\d+")


def _no_argument(kind: str, argument: str | None) -> None:
    if argument is not None:
        raise PolicySpecError(f"policy {kind!r} takes no argument, got {kind}:{argument}")


def _random(argument: str | None, orders: OrderSet | None) -> AgentPolicyFactory:
    if argument is None:
        policy = RandomPolicy()
    elif argument.isdigit():
        policy = RandomPolicy(int(argument))
    else:
        raise PolicySpecError(f"random:N needs a non-negative integer stream N, got {argument!r}")
    return lambda agent: policy


def _first_valid(argument: str | None, orders: OrderSet | None) -> AgentPolicyFactory:
    _no_argument("first-valid", argument)
    policy = FirstValidPolicy()
    return lambda agent: policy


def _last_valid(argument: str | None, orders: OrderSet | None) -> AgentPolicyFactory:
    _no_argument("last-valid", argument)
    policy = LastValidPolicy()
    return lambda agent: policy


def _replay(argument: str | None, orders: OrderSet | None) -> AgentPolicyFactory:
    if not argument:
        raise PolicySpecError("replay needs a trace file: replay:FILE")
    try:
        trace = read_trace(argument)
    except TraceFormatError as error:
        raise ReplayTraceError(str(error)) from None
    policy = ReplayPolicy(trace, argument)
    return lambda agent: policy


_KINDS: dict[str, PolicyKindBuilder] = {
    "random": _random,
    "first-valid": _first_valid,
    "last-valid": _last_valid,
    "replay": _replay,
    **LEARNED_KINDS,
    ONNX_KIND: onnx_policy_kind,
}


def _rule_factory(agent_of_rule: AgentId, index: int, text: str) -> AgentPolicyFactory:
    def make(agent: AgentId) -> Policy:
        if agent != agent_of_rule:
            letter = RULE_LETTERS[agent]
            raise PolicySpecError(f"rule {text!r} is a rule of {AGENT_NAMES[agent_of_rule]}, not of"
                                  f" {AGENT_NAMES[agent]} (its rules are {letter}0..{letter}7)")
        return RulePolicy(agent, index)

    return make


def _agent_factory(text: str, orders: OrderSet | None) -> AgentPolicyFactory:
    """Parse one AGENT_SPEC."""
    rule = parse_rule(text)
    if rule is not None:
        return _rule_factory(rule[0], rule[1], text)
    kind, colon, argument = text.partition(":")
    builder = _KINDS.get(kind)
    if builder is None:
        raise PolicySpecError(f"unknown policy {text!r}: expected one of {', '.join(sorted(_KINDS))}, a rule"
                              f" F0..F7 / P0..P7 / R0..R7 / S0..S7, or a combination like F3-P7-R4-S2")
    return builder(argument if colon else None, orders)


def source_of(policy: Policy) -> dict[str, str]:
    """{"spec", "path"} of a policy read from files (learned ones), else {}."""
    source = getattr(policy, "source", None)
    return {"spec": source.spec, "path": source.path} if isinstance(source, PolicySource) else {}


def provenance(policy: Policy) -> dict[str, str]:
    """{"policy_id"} plus, for a policy read from files, its "spec" and "path"."""
    return {"policy_id": policy.policy_id, **source_of(policy)}


@dataclass(frozen=True)
class JointPolicy:
    """The four agents' policies, indexable by AgentId."""

    policies: tuple[Policy, Policy, Policy, Policy]

    def __getitem__(self, agent: AgentId | int) -> Policy:
        return self.policies[agent]

    @property
    def name(self) -> str:
        """'F3-P7-R4-S2' for four rules, the common id when all agents share one, else 'fr=…,pc=…,pr1=…,pr2=…'."""
        ids = [policy.policy_id for policy in self.policies]
        if all(isinstance(policy, RulePolicy) for policy in self.policies):
            return "-".join(ids)
        if len(set(ids)) == 1:
            return ids[0]
        return ",".join(f"{name.lower()}={policy_id}" for name, policy_id in zip(AGENT_NAMES, ids, strict=True))

    @property
    def provenance(self) -> dict[str, dict[str, str]]:
        """Agent name → {"policy_id"} plus, for policies read from files (learned ones), their "spec" and "path":
        what every result, summary and bag records of the policies that ran."""
        return {name: provenance(policy) for name, policy in zip(AGENT_NAMES, self.policies, strict=True)}

    @property
    def builtin_ids(self) -> tuple[str, str, str, str] | None:
        """The four policy ids when the compiled core can run every agent's policy itself (first-valid,
        last-valid, random:N and the §17 rules, with the same results), else None."""
        if not all(isinstance(policy, _BUILTIN_TYPES) for policy in self.policies):
            return None
        return tuple(policy.policy_id for policy in self.policies)  # type: ignore[return-value]


def _per_agent_texts(spec: str) -> dict[AgentId, str]:
    """Split 'fr=F3,pc=random,default=first-valid' into one AGENT_SPEC per agent."""
    named: dict[str, str] = {}
    for part in spec.split(","):
        role, equals, text = (piece.strip() for piece in part.partition("="))
        if not equals or not text:
            raise PolicySpecError(f"policy spec {spec!r}: part {part.strip()!r} must be ROLE=POLICY")
        role = role.lower()
        if role not in _ROLE_NAMES and role != _DEFAULT_ROLE:
            raise PolicySpecError(f"policy spec {spec!r}: unknown role {role!r} in part {part.strip()!r}, expected"
                                  f" one of {', '.join([*_ROLE_NAMES, _DEFAULT_ROLE])}")
        if role in named:
            raise PolicySpecError(f"policy spec {spec!r}: role {role!r} is given twice")
        named[role] = text
    default = named.pop(_DEFAULT_ROLE, None)
    missing = [role for role in _ROLE_NAMES if role not in named]
    if missing and default is None:
        raise PolicySpecError(f"policy spec {spec!r}: no policy for {', '.join(missing)} (name all four agents"
                              f" or add default=POLICY)")
    return {agent: named.get(role, default) for role, agent in _ROLE_NAMES.items()}  # type: ignore[misc]


def _joint_texts(spec: str) -> dict[AgentId, str]:
    spec = spec.strip()
    if not spec:
        raise PolicySpecError("empty policy spec")
    role, equals, _ = spec.partition("=")
    if equals and ":" not in role:  # 'ROLE=…'; an '=' after a kind's colon belongs to its argument
        return _per_agent_texts(spec)
    if _RULE_COMBINATION.fullmatch(spec):
        return dict(zip(AgentId, spec.split("-"), strict=True))
    return dict.fromkeys(AgentId, spec)


def resolve(spec: str, orders: OrderSet | None = None) -> JointPolicy:
    """The four agents' policies for a joint spec (see the module docstring) on the order set in use."""
    texts = _joint_texts(spec)
    factories: dict[str, AgentPolicyFactory] = {}
    policies = []
    for agent, text in texts.items():
        # one parse per distinct text, so e.g. a replayed trace is read once for all agents
        if text not in factories:
            factories[text] = _agent_factory(text, orders)
        try:
            policies.append(factories[text](agent))
        except PolicySpecError as error:
            raise PolicySpecError(f"policy spec {spec!r}: {error}") from None
    return JointPolicy(tuple(policies))  # type: ignore[arg-type]


def resolve_agent(spec: str, agent: AgentId, orders: OrderSet | None = None) -> Policy:
    """The policy of one agent (e.g. for the ROS agent node of that role): a joint spec or an AGENT_SPEC."""
    texts = _joint_texts(spec)
    try:
        return _agent_factory(texts[AgentId(agent)], orders)(AgentId(agent))
    except PolicySpecError as error:
        raise PolicySpecError(f"policy spec {spec!r} for {AGENT_NAMES[agent]}: {error}") from None

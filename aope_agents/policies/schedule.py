"""Scheduled policy swaps: `--swap-at "TIME:AGENT=SPEC;…"` of launch.sh and evaluate.sh, parsed here only.

Each part switches AGENT (fr, pc, pr1, pr2) to the agent spec SPEC (aope_agents.policies.registry) at its first
request whose frame is ≥ 10·TIME (TIME in sim seconds; frames are ticks), in every episode. Which policy answers is
decided by the request's frame alone, so each episode starts with the agent's own policy again and a mid-episode
swap gives the same episode in lockstep, headless or over ROS. An agent's policy with swaps is a ScheduledPolicy:
announced as its first policy (the one that starts every episode), needing what any of its policies needs, and
answering each decision with `answering(policy, frame)`, whose id the answer carries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aope_agents.policies.errors import PolicySpecError
from aope_agents.policies.policy import Policy, PolicyBatch, PolicyRequest, PolicySource
from aope_agents.policies.registry import JointPolicy, resolve_agent
from aope_interfaces_py.agents import AGENT_NAMES, TICKS_PER_S, AgentId
from aope_sim_node.sim.orders import OrderSet

__all__ = ["ScheduledPolicy", "Swap", "agent_with_swaps", "answering", "parse_swaps", "with_swaps"]

_ROLES = {name.lower(): AgentId[name] for name in AGENT_NAMES}


@dataclass(frozen=True)
class Swap:
    """One part of a --swap-at schedule."""

    time_s: float
    agent: AgentId
    spec: str

    @property
    def frame(self) -> int:
        """The first frame at which the swapped-in policy answers: the smallest tick ≥ 10·TIME."""
        return math.ceil(round(self.time_s * TICKS_PER_S, 6))


def parse_swaps(text: str | None, flag: str = "--swap-at") -> tuple[Swap, ...]:
    """The swaps of `TIME:AGENT=SPEC;…` ('' or None: none), in the order given; PolicySpecError naming the bad part."""
    swaps = []
    for part in (text or "").split(";"):
        if not part.strip():
            continue

        def bad(why: str, part: str = part) -> PolicySpecError:
            return PolicySpecError(f"{flag} {text!r}: part {part.strip()!r}: {why} (expected TIME:AGENT=SPEC, e.g. "
                                   "1500:pc=random)")

        time_text, colon, rest = part.partition(":")
        role, equals, spec = rest.partition("=")
        if not colon or not equals:
            raise bad("no TIME: or AGENT=")
        try:
            time_s = float(time_text)
        except ValueError:
            raise bad(f"TIME {time_text.strip()!r} is not a number of sim seconds") from None
        if not math.isfinite(time_s) or time_s < 0:
            raise bad(f"TIME {time_text.strip()!r} must be a finite number of sim seconds >= 0")
        if role.strip().lower() not in _ROLES:
            raise bad(f"AGENT {role.strip()!r} is not one of {', '.join(_ROLES)}")
        if not spec.strip():
            raise bad("SPEC is empty")
        swaps.append(Swap(time_s, _ROLES[role.strip().lower()], spec.strip()))
    return tuple(swaps)


class ScheduledPolicy:
    """`first` until the first frame of a swap, then that swap's policy (the latest swap whose frame is reached)."""

    def __init__(self, first: Policy, swaps: list[tuple[int, Policy]]) -> None:
        self.first = first
        self.swaps = sorted(swaps, key=lambda swap: swap[0])  # stable: of two swaps at one frame the later counts
        self._all = (first, *(policy for _, policy in self.swaps))
        """every policy of the schedule: index 0 `first`, i + 1 swap i's"""

    def at(self, frame: int) -> Policy:
        """The policy that answers a request of this frame."""
        return self._all[self._index_at(frame)]

    def _index_at(self, frame: int) -> int:
        """0 for `first`, i + 1 for swap i."""
        index = 0
        for i, (first_frame, _) in enumerate(self.swaps):
            if frame < first_frame:
                break
            index = i + 1
        return index

    @property
    def policy_id(self) -> str:
        return self.first.policy_id

    @property
    def source(self) -> PolicySource | None:
        return getattr(self.first, "source", None)

    @property
    def needs_actor_input(self) -> bool:
        return any(policy.needs_actor_input for policy in self._all)

    @property
    def needs_rule_features(self) -> bool:
        return any(policy.needs_rule_features for policy in self._all)

    def check_fits(self, agent: AgentId, n_actions: int, orders_name: str) -> None:
        for policy in self._all:
            policy.check_fits(agent, n_actions, orders_name)

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        return self.at(request.frame).act(request)

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        if batch.frames is None:
            raise PolicySpecError("a policy with scheduled swaps needs the frames of a batch's requests")
        actions = np.zeros(len(batch.ks), np.int64)
        log_probs = np.zeros(len(batch.ks))
        answering_index = np.array([self._index_at(frame) for frame in batch.frames.tolist()], np.int64)
        for index in np.unique(answering_index).tolist():
            rows = np.flatnonzero(answering_index == index)
            actions[rows], log_probs[rows] = self._all[index].act_batch(_rows_of(batch, rows))
        return actions, log_probs


def _rows_of(batch: PolicyBatch, rows: np.ndarray) -> PolicyBatch:
    def pick(values: np.ndarray | None) -> np.ndarray | None:
        return None if values is None else values[rows]

    return PolicyBatch(agent=batch.agent, seeds=batch.seeds[rows], ks=batch.ks[rows], masks=batch.masks[rows],
                       actor_inputs=pick(batch.actor_inputs), rule_features=pick(batch.rule_features),
                       frames=pick(batch.frames))


def answering(policy: Policy, frame: int) -> Policy:
    """The policy that answers a request of `frame`: a scheduled one's at that frame, else the policy itself."""
    return policy.at(frame) if isinstance(policy, ScheduledPolicy) else policy


def agent_with_swaps(policy: Policy, agent: AgentId, swaps: tuple[Swap, ...], orders: OrderSet | None) -> Policy:
    """`policy` with the swaps of `agent` (their specs resolved for it), or `policy` itself when it has none."""
    own = [swap for swap in swaps if swap.agent == agent]
    if not own:
        return policy
    return ScheduledPolicy(policy, [(swap.frame, resolve_agent(swap.spec, agent, orders)) for swap in own])


def with_swaps(joint: JointPolicy, swaps: tuple[Swap, ...], orders: OrderSet | None) -> JointPolicy:
    """The joint policy with each agent's swaps."""
    if not swaps:
        return joint
    return JointPolicy(tuple(agent_with_swaps(joint[agent], agent, swaps, orders)  # type: ignore[arg-type]
                             for agent in AgentId))

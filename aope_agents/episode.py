"""Run one episode headless: a Simulator, four policies, one loop (the PettingZoo AEC shape).

The answering policy's needs decide what is built for each decision: actor_input and rule_features are asked
from the simulator only when that policy reads them, which is what keeps the Python-called path fast.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from aope_agents.policy import PolicyRequest
from aope_agents.registry import JointPolicy
from aope_sim_node.api import DecisionRequest, EpisodeEnd

if TYPE_CHECKING:
    from aope_sim_node.core import Simulator

__all__ = ["DecisionHook", "policy_request", "run_episode"]

DecisionHook = Callable[[DecisionRequest, int, float], None]
"""Called with (request, action, log_prob) after the policy answered and before the action is applied, so the
hook may still read the pending request's lazy payloads (observation, actor_input, global_state)."""


def policy_request(sim: Simulator, request: DecisionRequest, needs_actor_input: bool,
                   needs_rule_features: bool) -> PolicyRequest:
    """The request as a policy sees it, with only the payloads it needs."""
    return PolicyRequest(
        seed=request.seed,
        k=request.k,
        agent=request.agent,
        conveyor=request.conveyor,
        frame=request.frame,
        mask=request.mask,
        actor_input=sim.actor_input() if needs_actor_input else None,
        rule_features=sim.rule_features() if needs_rule_features else None,
    )


def run_episode(sim: Simulator, policy: JointPolicy, seed: int, on_decision: DecisionHook | None = None) -> EpisodeEnd:
    """reset(seed), then ask the deciding agent's policy and step until the episode ends."""
    request: DecisionRequest | EpisodeEnd = sim.reset(seed)
    while isinstance(request, DecisionRequest):
        agent_policy = policy[request.agent]
        action, log_prob = agent_policy.act(policy_request(sim, request, agent_policy.needs_actor_input,
                                                           agent_policy.needs_rule_features))
        if on_decision is not None:
            on_decision(request, action, log_prob)
        request = sim.step(action)
    return request

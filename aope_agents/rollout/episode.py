"""Run one episode headless: a Simulator, four policies, one loop (the PettingZoo AEC shape).

The answering policy's needs decide what is built for each decision: actor_input and rule_features are asked
from the simulator only when that policy reads them, which is what keeps the Python-called path fast.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

from aope_agents.policies.policy import PolicyBatch, PolicyRequest
from aope_agents.policies.registry import JointPolicy
from aope_interfaces_py.agents import AGENT_NAMES, RULE_FEATURE_DIMS, AgentId
from aope_sim_node.sim.contract import DecisionRequest, EpisodeEnd

if TYPE_CHECKING:
    from aope_sim_node.sim.simulator import Simulator, VecSimulator

__all__ = ["DecisionHook", "LockstepHook", "policy_request", "run_episode", "run_vec_episodes"]

DecisionHook = Callable[[DecisionRequest, int, float], None]
"""Called with (request, action, log_prob) after the policy answered and before the action is applied, so the
hook may still read the pending request's lazy payloads (observation, actor_input, global_state)."""


class LockstepHook(Protocol):
    """Sees every lockstep step of run_vec_episodes: what was asked and answered, before the actions apply."""

    needs_actor_inputs: bool
    """build the actor inputs at every step, whatever the policies read"""

    def begin_step(self, vec: VecSimulator) -> None:
        """A lockstep step begins (the pending requests' payloads may be read from vec)."""

    def answered(self, agent: AgentId, rows: np.ndarray, batch: PolicyBatch, actor_inputs: np.ndarray | None,
                 actions: np.ndarray, log_probs: np.ndarray) -> None:
        """`agent`'s policy answered the episodes `rows` (batch: what it was asked; actor_inputs: all rows')."""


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


def run_vec_episodes(vec: VecSimulator, policy: JointPolicy, seeds: Sequence[int] | np.ndarray,
                     hook: LockstepHook | None = None) -> list[EpisodeEnd]:
    """Run vec.n episodes in lockstep: each step answers the pending requests of one agent with one act_batch call
    per agent (the way a learned policy answers 64 episodes with one forward pass); `hook` sees each step."""
    if len(seeds) != vec.n:
        raise ValueError(f"run_vec_episodes: {len(seeds)} seeds for a VecSimulator of {vec.n} episodes")
    vec.reset(np.asarray(seeds, dtype=np.int64))
    actions = np.zeros(vec.n, np.int64)
    inputs_always = hook is not None and hook.needs_actor_inputs
    while not vec.all_done:
        pending = [AgentId(a) for a in np.unique(vec.agent[~vec.done])]
        # the simulator fills these for all episodes at once, so ask only when someone reads them
        actor_inputs = (vec.actor_inputs() if inputs_always or any(policy[a].needs_actor_input for a in pending)
                        else None)
        rule_features = vec.rule_features() if any(policy[a].needs_rule_features for a in pending) else None
        if hook is not None:
            hook.begin_step(vec)
        for agent in pending:
            rows = np.flatnonzero(vec.agent == agent)
            agent_policy = policy[agent]
            n_actions = vec.dims.n_actions[agent]
            batch = PolicyBatch(  # row selections are copies: they outlive the step
                agent=agent,
                seeds=vec.seeds[rows],
                ks=vec.k[rows],
                masks=vec.masks[rows, :n_actions],
                actor_inputs=(actor_inputs[rows, : vec.dims.actor_input[agent]] if agent_policy.needs_actor_input
                              else None),
                rule_features=(rule_features[rows, :n_actions, : RULE_FEATURE_DIMS[agent]]
                               if agent_policy.needs_rule_features else None),
                frames=vec.frame[rows],
            )
            chosen, log_probs = agent_policy.act_batch(batch)
            actions[rows] = chosen
            if hook is not None:
                hook.answered(agent, rows, batch, actor_inputs, chosen, log_probs)
        vec.step(actions)
    return [EpisodeEnd(int(vec.seeds[i]), int(vec.t_end[i]),
                       dict(zip(AGENT_NAMES, map(int, vec.decisions[i]), strict=True))) for i in range(vec.n)]

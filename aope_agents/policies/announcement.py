"""An agent's policy_info announcement: one builder for the agent node and for bags written without ROS."""

from __future__ import annotations

from typing import Any

from aope_agents.policies.policy import Policy
from aope_agents.policies.registry import source_of
from aope_interfaces_py.agents import OBS_DIMS, RULE_FEATURE_DIMS, AgentId
from aope_interfaces_py.codec import PolicyInfoMsg
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.simulator import Dimensions

__all__ = ["OrderFacts", "policy_info"]


class OrderFacts:
    """What an announcement says of the order set, computed once (the sha256 and the counts walk the order data)."""

    def __init__(self, orders: OrderSet) -> None:
        self.n_actions = Dimensions(orders).n_actions
        self.fields: dict[str, Any] = {"n_ship": orders.n_ship, "n_type": orders.n_type, "n_items": orders.n_items,
                                       "orders": orders.name, "orders_sha256": orders.sha256}


def policy_info(run: int, agent: AgentId, policy: Policy, facts: OrderFacts, change: int = 0,
                k_from: int = 0) -> PolicyInfoMsg:
    """The announcement of `policy` answering `agent`'s decisions from k_from on (the agent's change-th)."""
    return PolicyInfoMsg(
        run=run, agent=agent, change=change, k_from=k_from, obs_dim=OBS_DIMS[agent], n_actions=facts.n_actions[agent],
        rule_feature_dim=RULE_FEATURE_DIMS[agent], needs_actor_input=policy.needs_actor_input,
        needs_rule_features=policy.needs_rule_features, policy=policy.policy_id, source=source_of(policy),
        **facts.fields)

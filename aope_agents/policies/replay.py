"""`replay:FILE`: answer decision k with the action of decision k of a trace.

The orders and the seed come from the command line, not from the trace. Replaying only makes sense if the
simulator asks exactly what the trace recorded, so any difference in agent, frame or mask is an error naming k.
"""

from __future__ import annotations

import numpy as np

from aope_agents.policies.errors import ReplayMismatchError
from aope_agents.policies.policy import PolicyBatch, PolicyRequest
from aope_sim_node.sim.traces import Trace
from aope_interfaces_py.agents import AGENT_NAMES, AgentId

__all__ = ["ReplayPolicy"]


class ReplayPolicy:
    """The actions of one trace, for every agent (the trace holds the joint decision sequence)."""

    needs_actor_input = False
    needs_rule_features = False

    def __init__(self, trace: Trace, spec_path: str) -> None:
        self.trace = trace
        self._spec_path = spec_path

    @property
    def policy_id(self) -> str:
        return f"replay:{self._spec_path}"

    def check_fits(self, agent: AgentId, n_actions: int, orders_name: str) -> None:
        """Before any decision (e.g. before an agent node takes this policy): the trace was recorded on these
        orders and its decisions of `agent` have `n_actions` actions; ReplayMismatchError names what differs."""
        dataset = self.trace.header.get("dataset")
        if dataset != orders_name:
            raise ReplayMismatchError(f"replay of {self.trace.path}: the trace was recorded on orders {dataset!r},"
                                      f" this agent runs {orders_name!r}")
        for decision in self.trace.decisions:
            if decision.agent == agent and decision.mask.size != n_actions:
                raise ReplayMismatchError(f"replay of {self.trace.path}, decision k={decision.k}: "
                                          f"{AGENT_NAMES[agent]} has {decision.mask.size} actions in the trace, "
                                          f"{n_actions} here")

    def _action(self, k: int, agent: AgentId, frame: int | None, mask: np.ndarray) -> int:
        where = f"replay of {self.trace.path}, decision k={k}"
        if not 0 <= k < len(self.trace.decisions):
            raise ReplayMismatchError(f"{where}: the trace has only {len(self.trace.decisions)} decisions")
        recorded = self.trace.decisions[k]
        if recorded.agent != agent:
            raise ReplayMismatchError(f"{where}: agent {AGENT_NAMES[agent]} asks, the trace has"
                                      f" {AGENT_NAMES[recorded.agent]}")
        if frame is not None and recorded.frame != frame:
            raise ReplayMismatchError(f"{where}: frame {frame}, the trace has {recorded.frame}")
        if recorded.mask.shape != mask.shape or not np.array_equal(recorded.mask, mask != 0):
            raise ReplayMismatchError(f"{where}: mask {np.asarray(mask).astype(int).tolist()}, the trace has"
                                      f" {recorded.mask.tolist()}")
        return recorded.action

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        return self._action(request.k, request.agent, request.frame, np.asarray(request.mask)), 0.0

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        """A batch carries no frames, so only agent and mask are checked row by row."""
        actions = [self._action(int(k), batch.agent, None, np.asarray(mask))
                   for k, mask in zip(batch.ks, batch.masks, strict=True)]
        return np.array(actions, dtype=np.int64), np.zeros(len(actions))

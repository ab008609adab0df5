"""Policies that look only at the mask: `random:N`, `first-valid`, `last-valid`.

They serve every agent (the agent comes with the request) and their answers depend on the request alone, so
one object answers all four agents, in any process, in any order.
"""

from __future__ import annotations

import math

import numpy as np

from aope_sim_node.sim.counter_rng import agent_key, choose_valid_batch, choose_valid_keyed
from aope_agents.policies.errors import NoValidActionError
from aope_agents.policies.policy import PolicyBatch, PolicyRequest
from aope_interfaces_py.agents import AgentId

__all__ = ["FirstValidPolicy", "LastValidPolicy", "RandomPolicy"]


def _valid_rows(masks: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """masks as booleans, after checking that every row has a legal action."""
    valid = np.asarray(masks) != 0
    empty = ~valid.any(axis=1)
    if empty.any():
        row = int(np.flatnonzero(empty)[0])
        raise NoValidActionError(f"no valid action in batch row {row} (k={int(ks[row])}): the mask is all zeros")
    return valid


class RandomPolicy:
    """Uniform over the valid actions, drawn from aope_sim_node.sim.counter_rng keyed by (seed, agent, k, stream)."""

    needs_actor_input = False
    needs_rule_features = False

    def __init__(self, stream: int = 0) -> None:
        if stream < 0:
            raise ValueError(f"random policy stream must be >= 0, got {stream}")
        self.stream = stream
        # (seed, agent, agent_key): a memo of the last key, which an episode's decisions of one agent share
        self._last_key = (-1, -1, 0)
        self._neg_log_table = np.zeros(0)

    @property
    def policy_id(self) -> str:
        return f"random:{self.stream}"

    def check_fits(self, agent: AgentId, n_actions: int, orders_name: str) -> None:
        """Nothing to check: any mask of any agent has its valid actions."""

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        seed, agent, key = self._last_key
        if seed != request.seed or agent != request.agent:
            seed, agent, key = request.seed, int(request.agent), agent_key(request.seed, int(request.agent))
            self._last_key = (seed, agent, key)
        action, n_valid = choose_valid_keyed(request.mask, key, request.k, self.stream)
        return action, -math.log(n_valid)

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        actions, n_valid = choose_valid_batch(batch.masks, batch.seeds, int(batch.agent), batch.ks, self.stream)
        return actions, self._neg_log(n_valid)

    def _neg_log(self, n_valid: np.ndarray) -> np.ndarray:
        """−log(n) looked up in a table of math.log values (np.log may differ in the last bit from act()'s)."""
        largest = int(n_valid.max(initial=0))
        if largest > self._neg_log_table.size:
            self._neg_log_table = np.array([-math.log(n) for n in range(1, largest + 1)])
        return self._neg_log_table[n_valid - 1]


class _IndexPolicy:
    """A deterministic choice made from the valid-action rows alone; act() is act_batch() on one row."""

    policy_id: str
    needs_actor_input = False
    needs_rule_features = False

    @staticmethod
    def _choose(valid: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def check_fits(self, agent: AgentId, n_actions: int, orders_name: str) -> None:
        """Nothing to check: any mask of any agent has its valid actions."""

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        return int(self._choose(_valid_rows(request.mask[None, :], np.array([request.k])))[0]), 0.0

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        valid = _valid_rows(batch.masks, batch.ks)
        return self._choose(valid).astype(np.int64), np.zeros(len(valid))


class FirstValidPolicy(_IndexPolicy):
    """The lowest valid action index (the `first-valid` policy of the shared traces)."""

    policy_id = "first-valid"

    @staticmethod
    def _choose(valid: np.ndarray) -> np.ndarray:
        return valid.argmax(axis=1)


class LastValidPolicy(_IndexPolicy):
    """The highest valid action index."""

    policy_id = "last-valid"

    @staticmethod
    def _choose(valid: np.ndarray) -> np.ndarray:
        return valid.shape[1] - 1 - valid[:, ::-1].argmax(axis=1)

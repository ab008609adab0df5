"""The one Policy interface used by the agent nodes, the headless collector and the evaluator (no ROS import).

A policy answers a decision request with (action, log_probability). It announces what it needs besides the
mask (`needs_actor_input`, `needs_rule_features`) so that callers build — or send over ROS — only that.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from aope_interfaces_py.agents import AgentId

__all__ = ["Policy", "PolicyBatch", "PolicyRequest", "PolicySource"]


@dataclass(frozen=True)
class PolicySource:
    """Where a policy's parameters came from (learned policies carry one as `source`; rules need none)."""

    spec: str
    """the agent spec that was resolved, e.g. 'ckpt:runs/a@best'"""
    path: str
    """the file or directory read, e.g. 'runs/a/checkpoints/best'"""


@dataclass(frozen=True)
class PolicyRequest:
    """One decision as a policy sees it."""

    seed: int
    """Episode seed (keys the counter-based generator of sampling policies)."""
    k: int
    """Index in the episode's joint decision sequence."""
    agent: AgentId
    conveyor: int
    frame: int
    mask: np.ndarray
    """int8 0/1, one entry per action (1 = legal)."""
    actor_input: np.ndarray | None = None
    """observation ++ mask ++ [frame/5e4]; present when the policy needs it."""
    rule_features: np.ndarray | None = None
    """§17 true-state features (n_actions × columns, aope_sim_node.sim.contract); present when the policy needs it."""


@dataclass(frozen=True)
class PolicyBatch:
    """Many decisions of one agent at once (e.g. the pending requests of a vectorised simulator)."""

    agent: AgentId
    seeds: np.ndarray
    """int64 [N]"""
    ks: np.ndarray
    """int64 [N]"""
    masks: np.ndarray
    """int8 [N, n_actions]"""
    actor_inputs: np.ndarray | None = None
    """float64 [N, input_dim]"""
    rule_features: np.ndarray | None = None
    """float64 [N, n_actions, columns]"""
    frames: np.ndarray | None = None
    """int64 [N]: the requests' frames (a policy with scheduled swaps reads them, aope_agents.policies.schedule)"""


@runtime_checkable
class Policy(Protocol):
    """Random, rule, replay and learned policies all implement this; none of them knows ROS."""

    @property
    def policy_id(self) -> str:
        """Stable id such as 'random:0', 'first-valid', 'F3' or (later) 'cdsc:LM@1a2b3c4d'."""

    @property
    def needs_actor_input(self) -> bool: ...

    @property
    def needs_rule_features(self) -> bool: ...

    def check_fits(self, agent: AgentId, n_actions: int, orders_name: str) -> None:
        """Before any decision: raise a PolicyError naming what differs when this policy cannot answer `agent`'s
        decisions of `n_actions` actions on the orders `orders_name` (a replay trace of other orders); policies
        that fit any agent, or were already checked when resolved for the orders, check nothing here."""

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        """Return (action, log-probability); 0.0 for deterministic policies."""

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised act: (actions int64 [N], log_probs float64 [N]), equal row by row to act()."""

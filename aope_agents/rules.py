"""The rule-based controllers of AOPE_SPEC.md §17: F0..F7 (FR), P0..P7 (PC), R0..R7 (PR1), S0..S7 (PR2).

A rule reads the pending request's true-state feature table (Simulator.rule_features(), one row per action,
layout in aope_sim_node/api.py) and picks, among the valid actions only, the best by a primary key, then by a
secondary key; any remaining tie goes to the lowest action index.

Every key is a linear form of the feature columns that the rule *minimises*, so one routine serves all 32 rules:
  FR  columns [items, types, shared types, new types]; F0 most items, F1 fewest items, F2 most types, F3 fewest
      types, F4..F7 the highest seed score w_s·shared + w_d·new with (w_s, w_d) = (1,0), (0,1), (1,−1), (−1,1).
  PC / PR1 / PR2 columns [count, distance]; rule 0 most count then closest, 1 most then farthest, 2 fewest then
      closest, 3 fewest then farthest, 4 closest then most, 5 closest then fewest, 6 farthest then most,
      7 farthest then fewest.
PR1 uses the head-item reading of §17.2: count = head-type run length R(c), distance = 82 − x_head(c).
"""

from __future__ import annotations

import re

import numpy as np

from aope_agents.errors import NoValidActionError, PolicySpecError
from aope_agents.policy import PolicyBatch, PolicyRequest
from aope_interfaces_py.agents import AGENT_NAMES, RULE_FEATURE_DIMS, AgentId

__all__ = ["RULES_PER_AGENT", "RULE_LETTERS", "RulePolicy", "parse_rule", "rule_keys"]

RULE_LETTERS: tuple[str, ...] = ("F", "P", "R", "S")
"""Rule-name letter per agent, in AgentId order."""

RULES_PER_AGENT = 8

_RULE_NAME = re.compile(r"([FPRS])(\d+)")

# FR: the key to minimise for each rule (columns items, types, shared, new); the secondary key is the action index
_FR_KEYS: tuple[tuple[float, ...], ...] = (
    (-1, 0, 0, 0),
    (1, 0, 0, 0),
    (0, -1, 0, 0),
    (0, 1, 0, 0),
    (0, 0, -1, 0),
    (0, 0, 0, -1),
    (0, 0, -1, 1),
    (0, 0, 1, -1),
)

# PC / PR1 / PR2: (primary, secondary) as (column, sign to minimise); column 0 = count, 1 = distance
_MOST, _FEWEST, _CLOSEST, _FARTHEST = (0, -1.0), (0, 1.0), (1, 1.0), (1, -1.0)
_COUNT_DISTANCE_KEYS: tuple[tuple[tuple[int, float], tuple[int, float]], ...] = (
    (_MOST, _CLOSEST),
    (_MOST, _FARTHEST),
    (_FEWEST, _CLOSEST),
    (_FEWEST, _FARTHEST),
    (_CLOSEST, _MOST),
    (_CLOSEST, _FEWEST),
    (_FARTHEST, _MOST),
    (_FARTHEST, _FEWEST),
)


def rule_keys(agent: AgentId, index: int) -> tuple[np.ndarray, ...]:
    """The weight vectors (one per key, most important first) whose products with a feature row are minimised."""
    if not 0 <= index < RULES_PER_AGENT:
        raise PolicySpecError(f"rule index must be 0..{RULES_PER_AGENT - 1}, got {index}")
    if agent == AgentId.FR:
        return (np.array(_FR_KEYS[index], dtype=np.float64),)
    keys = []
    for column, sign in _COUNT_DISTANCE_KEYS[index]:
        weights = np.zeros(RULE_FEATURE_DIMS[agent])
        weights[column] = sign
        keys.append(weights)
    return tuple(keys)


def parse_rule(name: str) -> tuple[AgentId, int] | None:
    """'F3' → (FR, 3); None when the text is not a rule name; PolicySpecError for an index outside 0..7."""
    match = _RULE_NAME.fullmatch(name)
    if match is None:
        return None
    index = int(match.group(2))
    if index >= RULES_PER_AGENT:
        raise PolicySpecError(f"rule {name!r}: the index must be 0..{RULES_PER_AGENT - 1}, got {index}")
    return AgentId(RULE_LETTERS.index(match.group(1))), index


def choose_lexicographic(masks: np.ndarray, features: np.ndarray, keys: tuple[np.ndarray, ...]) -> np.ndarray:
    """Per row: among the valid actions the one minimising keys[0]·f, then keys[1]·f, …, then the action index.

    masks [N, A], features [N, A, C]; the feature values are integers, so equality of key values is exact.
    """
    candidates = np.asarray(masks) != 0
    for key in keys:
        values = np.where(candidates, features @ key, np.inf)
        candidates &= values == values.min(axis=1, keepdims=True)
    return candidates.argmax(axis=1).astype(np.int64)


class RulePolicy:
    """One §17 rule for one agent, e.g. RulePolicy(AgentId.PC, 7) is 'P7'."""

    needs_actor_input = False
    needs_rule_features = True

    def __init__(self, agent: AgentId, index: int) -> None:
        self.agent = AgentId(agent)
        self.index = index
        self._keys = rule_keys(self.agent, index)

    @property
    def policy_id(self) -> str:
        return f"{RULE_LETTERS[self.agent]}{self.index}"

    def _check(self, agent: AgentId, masks: np.ndarray, features: np.ndarray | None, ks: np.ndarray) -> np.ndarray:
        if agent != self.agent:
            raise ValueError(f"rule {self.policy_id} is for {AGENT_NAMES[self.agent]}, asked for {AGENT_NAMES[agent]}"
                             f" at k={int(ks[0])}")
        expected = (*np.shape(masks), RULE_FEATURE_DIMS[agent])
        if features is None or features.shape != expected:
            got = None if features is None else features.shape
            raise ValueError(f"rule {self.policy_id} at k={int(ks[0])}: rule_features must have shape {expected},"
                             f" got {got}")
        empty = ~(np.asarray(masks) != 0).any(axis=1)
        if empty.any():
            row = int(np.flatnonzero(empty)[0])
            raise NoValidActionError(f"rule {self.policy_id}: no valid action at k={int(ks[row])}")
        return features

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        ks = np.array([request.k])
        masks = request.mask[None, :]
        features = None if request.rule_features is None else request.rule_features[None, :, :]
        features = self._check(request.agent, masks, features, ks)
        return int(choose_lexicographic(masks, features, self._keys)[0]), 0.0

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        features = self._check(batch.agent, batch.masks, batch.rule_features, batch.ks)
        return choose_lexicographic(batch.masks, features, self._keys), np.zeros(len(batch.ks))

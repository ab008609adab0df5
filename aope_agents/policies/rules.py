"""The rule-based controllers of AOPE_SPEC.md §17: F0..F7 (FR), P0..P7 (PC), R0..R7 (PR1), S0..S7 (PR2).

A rule reads the pending request's true-state feature table (Simulator.rule_features(), one row per action,
layout in aope_sim_node/sim/contract.py) and picks, among the valid actions only, the best by a primary key, then by a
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
from typing import Any

import numpy as np

from aope_agents.policies.errors import NoValidActionError, PolicySpecError
from aope_agents.policies.policy import PolicyBatch, PolicyRequest
from aope_interfaces_py.agents import AGENT_NAMES, RULE_FEATURE_DIMS, AgentId

__all__ = [
    "RULES_PER_AGENT",
    "RULE_LETTERS",
    "LinearForm",
    "RulePolicy",
    "choose_lexicographic",
    "parse_rule",
    "rule_keys",
]

RULE_LETTERS: tuple[str, ...] = ("F", "P", "R", "S")
"""Rule-name letter per agent, in AgentId order."""

RULES_PER_AGENT = 8

_RULE_NAME = re.compile(r"([FPRS])(\d+)")

LinearForm = tuple[tuple[int, float], ...]
"""A key as (column, weight) pairs: the key value of an action is Σ weight · features[column]."""

# FR: one key per rule (columns items, types, shared, new); ties go to the lowest action index
_FR_KEYS: tuple[LinearForm, ...] = (
    ((0, -1.0),),  # F0 most items
    ((0, 1.0),),  # F1 fewest items
    ((1, -1.0),),  # F2 most types
    ((1, 1.0),),  # F3 fewest types
    ((2, -1.0),),  # F4 most shared types
    ((3, -1.0),),  # F5 most new types
    ((2, -1.0), (3, 1.0)),  # F6 highest shared − new
    ((2, 1.0), (3, -1.0)),  # F7 highest new − shared
)

# PC / PR1 / PR2: (primary, secondary); column 0 = count, 1 = distance
_MOST, _FEWEST, _CLOSEST, _FARTHEST = ((0, -1.0),), ((0, 1.0),), ((1, 1.0),), ((1, -1.0),)
_COUNT_DISTANCE_KEYS: tuple[tuple[LinearForm, LinearForm], ...] = (
    (_MOST, _CLOSEST),
    (_MOST, _FARTHEST),
    (_FEWEST, _CLOSEST),
    (_FEWEST, _FARTHEST),
    (_CLOSEST, _MOST),
    (_CLOSEST, _FEWEST),
    (_FARTHEST, _MOST),
    (_FARTHEST, _FEWEST),
)


def rule_keys(agent: AgentId, index: int) -> tuple[LinearForm, ...]:
    """The keys of a rule, most important first; each is minimised over the valid actions."""
    if not 0 <= index < RULES_PER_AGENT:
        raise PolicySpecError(f"rule index must be 0..{RULES_PER_AGENT - 1}, got {index}")
    return (_FR_KEYS[index],) if agent == AgentId.FR else _COUNT_DISTANCE_KEYS[index]


def parse_rule(name: str) -> tuple[AgentId, int] | None:
    """'F3' → (FR, 3); None when the text is not a rule name; PolicySpecError for an index outside 0..7."""
    match = _RULE_NAME.fullmatch(name)
    if match is None:
        return None
    index = int(match.group(2))
    if index >= RULES_PER_AGENT:
        raise PolicySpecError(f"rule {name!r}: the index must be 0..{RULES_PER_AGENT - 1}, got {index}")
    return AgentId(RULE_LETTERS.index(match.group(1))), index


def _key_values(features: np.ndarray, form: LinearForm) -> np.ndarray:
    column, weight = form[0]
    values = features[..., column] * weight
    for column, weight in form[1:]:
        values = values + features[..., column] * weight
    return values


def choose_lexicographic(masks: np.ndarray, features: np.ndarray, keys: tuple[LinearForm, ...]) -> np.ndarray:
    """Per row: among the valid actions the one minimising keys[0], then keys[1], …, then the action index;
    −1 for a row without valid actions.

    masks [N, A], features [N, A, C]; the feature values are integers, so equality of key values is exact.
    """
    candidates = np.asarray(masks) != 0
    has_valid = candidates.any(axis=1)
    for key in keys:
        values = np.where(candidates, _key_values(features, key), np.inf)
        candidates &= values == values.min(axis=1, keepdims=True)
    return np.where(has_valid, candidates.argmax(axis=1), -1)


_KeyPlan = tuple[tuple[int, float, LinearForm], ...]
"""Per key: its first (column, weight) and the other terms, for _choose_one."""


def _choose_one(mask: list[Any], columns: dict[int, list[float]], keys: _KeyPlan) -> int | None:
    """choose_lexicographic for one decision on Python lists (columns: the feature columns the keys read): the same
    float64 operations in the same order, so the same choice; None when there is no valid action or a key value is
    NaN (choose_lexicographic decides those)."""
    candidates = [action for action, valid in enumerate(mask) if valid != 0]
    if not candidates:
        return None
    for column, weight, rest in keys:
        first = columns[column]
        if rest:
            values = []
            for action in candidates:
                value = first[action] * weight
                for other, other_weight in rest:
                    value = value + columns[other][action] * other_weight
                values.append(value)
        else:
            values = [first[action] * weight for action in candidates]
        total = sum(values)
        if total != total:  # a NaN (or +inf and -inf): numpy's min propagates it, so leave it to numpy
            return None
        best = min(values)
        candidates = [action for action, value in zip(candidates, values) if value == best]
    return candidates[0]


class RulePolicy:
    """One §17 rule for one agent, e.g. RulePolicy(AgentId.PC, 7) is 'P7'."""

    needs_actor_input = False
    needs_rule_features = True

    def __init__(self, agent: AgentId, index: int) -> None:
        self.agent = AgentId(agent)
        self.index = index
        self._keys = rule_keys(self.agent, index)
        self._key_plan: _KeyPlan = tuple((key[0][0], key[0][1], key[1:]) for key in self._keys)
        self._columns = sorted({column for key in self._keys for column, _ in key})
        self._shape = RULE_FEATURE_DIMS[self.agent]

    @property
    def policy_id(self) -> str:
        return f"{RULE_LETTERS[self.agent]}{self.index}"

    def check_fits(self, agent: AgentId, n_actions: int, orders_name: str) -> None:
        """Nothing to check: the registry gives a rule to its own agent only, and any orders have rule features."""

    def _choose(self, agent: AgentId, masks: np.ndarray, features: np.ndarray | None, ks: np.ndarray) -> np.ndarray:
        if agent != self.agent:
            raise ValueError(f"rule {self.policy_id} is for {AGENT_NAMES[self.agent]}, asked for {AGENT_NAMES[agent]}"
                             f" at k={int(ks[0])}")
        expected = (*masks.shape, RULE_FEATURE_DIMS[agent])
        if features is None or features.shape != expected:
            got = None if features is None else features.shape
            raise ValueError(f"rule {self.policy_id} at k={int(ks[0])}: rule_features must have shape {expected},"
                             f" got {got}")
        actions = choose_lexicographic(masks, features, self._keys)
        if actions.min(initial=0) < 0:
            row = int(np.flatnonzero(actions < 0)[0])
            raise NoValidActionError(f"rule {self.policy_id}: no valid action at k={int(ks[row])}")
        return actions

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        mask, features = request.mask, request.rule_features
        if (request.agent == self.agent and type(mask) is np.ndarray and type(features) is np.ndarray
                and features.dtype == np.float64 and mask.ndim == 1 and features.shape == (mask.size, self._shape)):
            # one decision of 3..42 actions: plain Python is several times faster than the array routine
            columns = {column: features[:, column].tolist() for column in self._columns}
            action = _choose_one(mask.tolist(), columns, self._key_plan)
            if action is not None:
                return action, 0.0
        features = None if request.rule_features is None else request.rule_features[None, :, :]
        action = self._choose(request.agent, np.asarray(request.mask)[None, :], features, np.array([request.k]))
        return int(action[0]), 0.0

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        actions = self._choose(batch.agent, np.asarray(batch.masks), batch.rule_features, batch.ks)
        return actions.astype(np.int64), np.zeros(len(batch.ks))

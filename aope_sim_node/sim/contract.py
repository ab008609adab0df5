"""The simulator's public data types and the contract every backend keeps (no ROS import).

Agent-iteration shape (one agent decides at a time, PettingZoo AEC style):

    sim = Simulator(orders)                # aope_sim_node.sim.simulator
    request = sim.reset(seed)              # DecisionRequest (k = 0: FR, frame 0)
    while isinstance(request, DecisionRequest):
        x = sim.actor_input()              # built only when asked, for the pending request
        request = sim.step(action)         # next DecisionRequest, or EpisodeEnd
    request.t_end, request.makespan_s, request.decisions

Lazy payloads of the pending request (all float64 numpy arrays, fresh copies):
  observation()   obs of §14.1–14.4 (7 / 28 / 27 / 119 values)
  actor_input()   observation ++ mask ++ [frame / 5e4]
  global_state()  the CDSC/CDIC critic input of §14.5 (177 + n_ship + n_type + 7 values)
  rule_features() the §17 true-state features, one row per action (invalid rows are 0):
                  FR  (n_ship × 4): [items Σneed, types (order lines), shared types (in R), new types (not in R)]
                  PC  (n_type × 2): [backlog pieces of the type, storage distance D_loc in px]
                  PR1 (3 × 2):      [head-type run length R(c), 82 − x_head(c) in px]
                  PR2 (4 × 2):      [total unsorted pieces of the box, |b − PR2.pos| in box steps]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from aope_interfaces_py.agents import AGENT_NAMES, AgentId, tick_to_s

__all__ = [
    "SEED_LIMIT",
    "Backend",
    "DecisionRequest",
    "EpisodeEnd",
    "SimError",
    "InvalidActionError",
    "StepOrderError",
    "episode_json",
    "episode_line",
    "episode_seeds",
]

SEED_LIMIT = 2**32
"""Episode seeds are integers 0 <= seed < 2^32 (the key of the noise generator, AOPE_SPEC.md §13)."""


def episode_seeds(first: int, count: int, seed_name: str = "--seed", count_name: str = "--episodes") -> range:
    """The seeds first … first+count−1 of `count` (>= 0) episodes: the one seed rule of every command,
    0 <= S and S + N − 1 < 2^32, checked before any work starts. The ValueError names the option (or
    parameter) and its value, e.g. '--seed 4294967295 with --episodes 2 (last seed 4294967296): …'."""
    if first < 0 or first + max(count, 1) - 1 >= SEED_LIMIT:
        given = f"{seed_name} {first}"
        if count > 1:
            given += f" with {count_name} {count} (last seed {first + count - 1})"
        raise ValueError(f"{given}: episode seeds must lie in 0..{SEED_LIMIT - 1} (0 <= S and S + N - 1 < 2^32)")
    return range(first, first + count)


class SimError(Exception):
    """Base of every simulator error."""


class InvalidActionError(SimError, ValueError):
    """An action outside the action space or masked out; the state is left unchanged."""


class StepOrderError(SimError, RuntimeError):
    """step() before reset() or after the episode's end."""


@dataclass(frozen=True)
class DecisionRequest:
    """The pending decision: who decides, when, and which actions are legal (mask 1 = legal)."""

    seed: int
    """Episode seed given to reset()."""
    k: int
    """0-based index in the joint decision sequence (§16.4 order)."""
    agent: AgentId
    conveyor: int
    """Deciding conveyor for PC (0..2), -1 for the other agents."""
    frame: int
    """Decision tick; 0..3 for the four reset decisions of FR."""
    mask: np.ndarray = field(repr=False)
    """int8 0/1 vector, one entry per action of this agent."""

    @property
    def agent_name(self) -> str:
        return AGENT_NAMES[self.agent]


@dataclass(frozen=True)
class EpisodeEnd:
    """The end of an episode (§1): T_end in ticks and the decision counts including the 4 reset decisions."""

    seed: int
    t_end: int
    decisions: dict[str, int]
    """{"FR": n, "PC": n, "PR1": n, "PR2": n}"""

    @property
    def makespan_s(self) -> float:
        return tick_to_s(self.t_end)

    @property
    def n_decisions(self) -> int:
        return sum(self.decisions.values())


def episode_json(end: EpisodeEnd) -> dict[str, Any]:
    """An ended episode in result files: seed, makespan_s, t_end and decisions."""
    return {"seed": end.seed, "makespan_s": end.makespan_s, "t_end": end.t_end, "decisions": dict(end.decisions)}


def episode_line(number: int, total: int | None, end: EpisodeEnd) -> str:
    """The line a command prints when an episode has ended, e.g. 'episode 2/3 seed 5: makespan 3352.9 s (t_end
    33529), 3020 decisions (FR 4 PC 1000 PR1 1008 PR2 1008)'. `number` counts from 1 (a bag's and a message's
    episode index from 0); `total` None: a serving deployment's episodes, asked for while it runs."""
    counts = " ".join(f"{agent} {n}" for agent, n in end.decisions.items())
    return (f"episode {number}{'' if total is None else f'/{total}'} seed {end.seed}: makespan {end.makespan_s:.1f} s"
            f" (t_end {end.t_end}), {end.n_decisions} decisions ({counts})")


class Backend(Protocol):
    """What the Python reference (aope_sim_node.sim.reference.ReferenceSim) and the compiled core
    (aope_sim_node.sim._core.Sim) both implement; aope_sim_node.sim.simulator.Simulator wraps either.

    Constructor: Backend(ship_types, ship_counts, type_locations) where ship_types[s] / ship_counts[s] are the
    order lines of shipment s (uniq_ship order) as type indices (uniq_type order) and piece counts in file
    order, and type_locations[j] is the storage location 0..5 of type j.
    """

    def reset(self, seed: int) -> None: ...
    @property
    def done(self) -> bool: ...
    @property
    def k(self) -> int: ...
    @property
    def agent(self) -> int: ...
    @property
    def conveyor(self) -> int: ...
    @property
    def frame(self) -> int: ...
    @property
    def tick(self) -> int:
        """Physical tick t (0 during the reset decisions)."""
    def mask(self) -> np.ndarray: ...
    def observation(self) -> np.ndarray: ...
    def actor_input(self) -> np.ndarray: ...
    def global_state(self) -> np.ndarray: ...
    def rule_features(self) -> np.ndarray: ...
    def step(self, action: int) -> bool:
        """Apply the action to the pending request; True when the episode has ended.
        Raises ValueError (invalid action, state unchanged) or RuntimeError (wrong call order)."""
    @property
    def t_end(self) -> int: ...
    @property
    def decision_counts(self) -> tuple[int, int, int, int]: ...
    def snapshot(self) -> dict: ...
    def set_event_recording(self, on: bool) -> None: ...
    def drain_events(self) -> list[tuple[int, str, int, str, str]]: ...

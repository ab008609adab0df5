"""A reusable conformance check for every way of driving the simulator (PettingZoo's api_test / seed_test, ours).

`Lanes` wraps a simulator as N episodes stepped together: a Simulator is one lane, a VecSimulator n lanes. The
checks take a factory `make(orders) -> Lanes`, so a new backend or driver gets them all by adding one factory:

- call order: step before reset and after the end raises StepOrderError; an illegal action raises
  InvalidActionError and changes nothing (the same action then works);
- seeding: an episode is a function of its seed (and the actions): the same seed twice, in any lane, after any
  other episode, gives the same decisions, frames, masks and end; another seed gives another episode;
- bad input: seeds outside 0..2^32−1 raise ValueError before anything changes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from aope_sim_node.sim.contract import DecisionRequest, InvalidActionError, StepOrderError
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.simulator import Simulator, VecSimulator
from tests.conftest import random_action

__all__ = ["FACTORIES", "Lanes", "check_bad_seeds", "check_call_order", "check_seeding"]

Episode = tuple[list[tuple[int, int, int, bytes]], int]
"""(decisions as (k, agent, frame, mask bytes), t_end)"""


class Lanes:
    """n episodes driven in lockstep, through either simulator class."""

    def __init__(self, sim: Simulator | VecSimulator) -> None:
        self.sim = sim
        self.n = sim.n if isinstance(sim, VecSimulator) else 1
        self._pending: DecisionRequest | None = None

    def reset(self, seeds: list[int]) -> None:
        if isinstance(self.sim, VecSimulator):
            self.sim.reset(seeds)
        else:
            (seed,) = seeds
            self._pending = self.sim.reset(seed)

    def pending(self) -> list[tuple[int, int, int, np.ndarray] | None]:
        """(k, agent, frame, mask) of each lane's pending decision, None where the episode has ended."""
        if isinstance(self.sim, VecSimulator):
            sim = self.sim
            return [None if sim.done[i] else
                    (int(sim.k[i]), int(sim.agent[i]), int(sim.frame[i]),
                     sim.masks[i, : sim.dims.n_actions[sim.agent[i]]].copy()) for i in range(sim.n)]
        request = self._pending
        return [None if request is None else (request.k, int(request.agent), request.frame, request.mask.copy())]

    def step(self, actions: list[int]) -> None:
        if isinstance(self.sim, VecSimulator):
            self.sim.step(actions)
            return
        result = self.sim.step(actions[0])
        self._pending = result if isinstance(result, DecisionRequest) else None
        self._t_end = None if self._pending is not None else result.t_end

    def done(self) -> bool:
        return all(request is None for request in self.pending())

    def t_end(self) -> list[int]:
        if isinstance(self.sim, VecSimulator):
            return self.sim.t_end.tolist()
        return [self._t_end]

    def play(self, seeds: list[int]) -> list[Episode]:
        """Whole episodes with the tests' seeded random choice among the valid actions."""
        self.reset(seeds)
        episodes: list[list[tuple[int, int, int, bytes]]] = [[] for _ in seeds]
        while not self.done():
            pending = self.pending()
            actions = []
            for lane, request in enumerate(pending):
                if request is None:
                    actions.append(0)
                    continue
                k, agent, frame, mask = request
                episodes[lane].append((k, agent, frame, mask.tobytes()))
                actions.append(random_action(mask, seeds[lane], agent, k))
            self.step(actions)
        return list(zip(episodes, self.t_end(), strict=True))


def _single(backend: str) -> Callable[[OrderSet], Lanes]:
    return lambda orders: Lanes(Simulator(orders, backend))


def _vector(backend: str, n: int) -> Callable[[OrderSet], Lanes]:
    return lambda orders: Lanes(VecSimulator(orders, n, backend))


FACTORIES: dict[str, Callable[[OrderSet], Lanes]] = {
    "Simulator-cpp": _single("cpp"),
    "Simulator-python": _single("python"),
    "VecSimulator-cpp": _vector("cpp", 3),
    "VecSimulator-python": _vector("python", 3),
}


def check_call_order(make: Callable[[OrderSet], Lanes], orders: OrderSet) -> None:
    lanes = make(orders)
    with pytest.raises(StepOrderError):
        lanes.step([0] * lanes.n)
    seeds = list(range(11, 11 + lanes.n))
    lanes.reset(seeds)
    for _ in range(5):  # past FR's reset decisions
        lanes.step([int(np.flatnonzero(p[3])[0]) for p in lanes.pending()])
    before = lanes.pending()
    illegal = []
    for request in before:
        invalid = np.flatnonzero(request[3] == 0)
        illegal.append(int(invalid[0]) if invalid.size else request[3].size)  # masked out, or out of range
    with pytest.raises(InvalidActionError):
        lanes.step(illegal)
    for was, now in zip(before, lanes.pending(), strict=True):
        assert was[:3] == now[:3] and was[3].tolist() == now[3].tolist()
    lanes.step([int(np.flatnonzero(p[3])[0]) for p in before])
    while not lanes.done():
        lanes.step([0 if p is None else int(np.flatnonzero(p[3])[0]) for p in lanes.pending()])
    assert all(t > 0 for t in lanes.t_end())
    with pytest.raises(StepOrderError):
        lanes.step([0] * lanes.n)


def check_seeding(make: Callable[[OrderSet], Lanes], orders: OrderSet) -> None:
    lanes = make(orders)
    n = lanes.n
    first = lanes.play([21 + i for i in range(n)])
    lanes.play([99 + i for i in range(n)])  # another episode in between must not matter
    again = lanes.play([21 + i for i in range(n)])
    assert first == again
    other = lanes.play([22 + i for i in range(n)])
    if n > 1:  # the same seed in another lane: the same episode
        assert other[:-1] == first[1:]
    assert other[-1] != first[-1]


def check_bad_seeds(make: Callable[[OrderSet], Lanes], orders: OrderSet) -> None:
    lanes = make(orders)
    for bad in (-1, 1 << 32):
        with pytest.raises(ValueError, match="seed"):
            lanes.reset([bad] * lanes.n)
    with pytest.raises(StepOrderError):  # nothing started
        lanes.step([0] * lanes.n)

"""The simulator's public API: one episode (`Simulator`) or many in lockstep (`VecSimulator`).

Both wrap a backend — the compiled core (aope_sim_node.sim.compiled) by default, the pure-Python reference with
AOPE_SIM_BACKEND=python — behind the agent-iteration shape documented in aope_sim_node.sim.contract. Snapshot layout
(`Simulator.snapshot()`), for drawing an episode:

    {"t", "phase" (carousel φ),
     "conveyors": [{"items": [[x, type], ...] head first, "loading_type" (-1 none), "put_countdown", "lock_x",
                    "n_loading", "n_picked" (items that left at the head so far: item i is the conveyor's
                    n_picked + i-th, which keeps an item's identity from snapshot to snapshot)}] × 3,
     "carousel": [type or -1 per slot 0..27]  (slot k is at position (k + phase) mod 28),
     "boxes": [{"ship", "unsorted": [[type, pieces], ...], "completed", "swap_timer"}] × 4,
     "pr1": {"started", "pos", "dir", "flags", "w_move", "w_rot", "w_pick", "w_place", "scheduled", "held": [types]},
     "pr2": {... same robot fields, "target" (-1 none), "held" (type or -1)},
     "n_backlog", "n_loading", "n_conv", "n_rot", "n_sorted", "n_alloc"}

Status events (`record_events(True)`, then `drain_events()`): tuples (tick, process, index, status, reason),
one whenever a unit's derived status changes, evaluated at the end of every tick. FR slot: swapping/"box swap",
working, idle; PC conveyor: blocked/"upstream item", loading, working, idle; PR1: idle/"not started",
waiting/"pick point", waiting/"carousel", idle, working; PR2: idle/"not started", waiting/"carousel", idle, working;
any unit whose decision run_until() deferred: waiting/"controller".
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence

import numpy as np

from aope_interfaces_py.agents import AGENT_NAMES, OBS_DIMS, RULE_FEATURE_DIMS, AgentId
from aope_sim_node.sim import compiled
from aope_sim_node.sim.contract import (
    Backend,
    DecisionRequest,
    EpisodeEnd,
    InvalidActionError,
    SEED_LIMIT,
    StepOrderError,
    episode_seeds,
)
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.reference import CRITIC_BASE, ReferenceSim

__all__ = ["BACKENDS", "Dimensions", "Simulator", "VecSimulator", "backend_name", "make_backend", "run_builtin_episodes"]

BACKENDS = ("cpp", "python")
_NO_TICK_LIMIT = 2**31 - 2
"""A tick no episode reaches (the core's t_max cap ends it long before)."""
_AGENT_IDS = tuple(AgentId)  # indexing a tuple is several times cheaper than calling the enum (hot path)


def backend_name(requested: str | None = None) -> str:
    """The backend to use: the argument, else $AOPE_SIM_BACKEND, else the compiled core when it is built."""
    name = requested or os.environ.get("AOPE_SIM_BACKEND") or "cpp"
    if name not in BACKENDS:
        raise ValueError(f"AOPE_SIM_BACKEND must be one of {', '.join(BACKENDS)}, got {name!r}")
    if name == "cpp" and not compiled.AVAILABLE:
        if requested or os.environ.get("AOPE_SIM_BACKEND"):
            raise ImportError("the compiled core aope_sim_node.sim._core is not built: run scripts/setup.sh")
        warnings.warn("aope_sim_node.sim._core is not built; using the pure-Python reference", RuntimeWarning, 2)
        return "python"
    return name


def make_backend(orders: OrderSet, name: str | None = None) -> Backend:
    if backend_name(name) == "cpp":
        return compiled.Sim(*orders.backend_args())
    return ReferenceSim(*orders.backend_args())


def run_builtin_episodes(
    orders: OrderSet, policy_ids: Sequence[str], seeds: Sequence[int], n_threads: int = 1
) -> list[EpisodeEnd]:
    """Whole episodes of built-in policies (first-valid, last-valid, random:N, the §17 rules; one id per agent in
    FR, PC, PR1, PR2 order) inside the compiled core, with the same results as calling them from Python."""
    t_end, decisions = compiled.run_episodes(
        *orders.backend_args(), np.asarray(seeds, dtype=np.int64), list(policy_ids), n_threads
    )
    return [
        EpisodeEnd(int(seed), int(t), dict(zip(AGENT_NAMES, map(int, counts), strict=True)))
        for seed, t, counts in zip(seeds, t_end, decisions, strict=True)
    ]


class Dimensions:
    """Action counts and input sizes of an order set (§14 tables)."""

    def __init__(self, orders: OrderSet) -> None:
        self.n_actions: tuple[int, ...] = (orders.n_ship, orders.n_type, 3, 4)
        self.actor_input: tuple[int, ...] = tuple(o + a + 1 for o, a in zip(OBS_DIMS, self.n_actions))
        self.global_state: int = CRITIC_BASE + sum(self.n_actions)
        self.max_actions: int = max(self.n_actions)
        self.max_actor_input: int = max(self.actor_input)
        self.rule_features: tuple[int, ...] = RULE_FEATURE_DIMS


class Simulator:
    """One AOPE episode at a time, one decision at a time (PettingZoo AEC shape)."""

    def __init__(self, orders: OrderSet, backend: str | None = None) -> None:
        self.orders = orders
        self.backend = backend_name(backend)
        self.dims = Dimensions(orders)
        self._sim = make_backend(orders, self.backend)
        self._seed: int | None = None
        self._pending: DecisionRequest | None = None

    @property
    def pending(self) -> DecisionRequest | None:
        """The decision waiting for an action, or None before reset() and after the end."""
        return self._pending

    def reset(self, seed: int) -> DecisionRequest:
        self._seed = episode_seeds(int(seed), 1, "episode seed")[0]
        self._sim.reset(self._seed)
        return self._next()

    def step(self, action: int) -> DecisionRequest | EpisodeEnd:
        if self._pending is None:
            raise StepOrderError("step() needs a pending decision: call reset(seed) first (or again after the end)")
        try:
            self._sim.step(int(action))
        except ValueError as error:
            raise InvalidActionError(str(error)) from None
        return self._next()

    def run_until(self, last_tick: int) -> DecisionRequest | EpisodeEnd | None:
        """Defer the pending decision and run the world on with its unit idle (compiled core: Sim.run_until), until
        tick last_tick has run (None) or another agent's decision is pending (that request), or the end."""
        sim = self._deferring("run_until")
        try:
            sim.run_until(int(last_tick))
        except RuntimeError as error:
            raise StepOrderError(str(error)) from None
        return self._next() if sim.done or sim.has_pending else self._stopped()

    def decide(self, agent: AgentId, action: int) -> None:
        """Apply `agent`'s pending or deferred decision where the world is now, without running on."""
        sim = self._deferring("decide")
        try:
            sim.decide(int(agent), int(action))
        except ValueError as error:
            raise InvalidActionError(str(error)) from None
        except RuntimeError as error:
            raise StepOrderError(str(error)) from None
        if self._pending is not None and self._pending.agent == agent:
            self._stopped()

    def resume(self) -> DecisionRequest | EpisodeEnd:
        """After decide(), with nothing deferred: run to the next decision, as step() does."""
        sim = self._deferring("resume")
        if sim.deferred():
            raise StepOrderError("resume() with deferred decisions: run_until() moves the world on tick by tick")
        sim.run_until(_NO_TICK_LIMIT)
        return self._next()

    def deferred(self) -> dict[AgentId, tuple[int, int]]:
        """The decisions put aside by run_until(): agent -> (k, frame) of its request."""
        return {_AGENT_IDS[agent]: value for agent, value in self._deferring("deferred").deferred().items()}

    def _deferring(self, what: str) -> Backend:
        if self.backend != "cpp":
            raise ValueError(f"{what}(): deferred decisions are run by the compiled core, not by the {self.backend} "
                             "backend")
        if self._seed is None:
            raise StepOrderError(f"{what}() needs an episode: call reset(seed) first")
        return self._sim

    def _stopped(self) -> None:
        self._pending = None

    def _next(self) -> DecisionRequest | EpisodeEnd:
        sim = self._sim
        if sim.done:
            self._pending = None
            counts = sim.decision_counts
            return EpisodeEnd(self._seed, sim.t_end, {name: int(n) for name, n in zip(AGENT_NAMES, counts)})
        self._pending = DecisionRequest(
            self._seed, sim.k, _AGENT_IDS[sim.agent], sim.conveyor, sim.frame, sim.mask()
        )
        return self._pending

    def _require_pending(self) -> Backend:
        if self._pending is None:
            raise StepOrderError("no pending decision: call reset(seed) first (or again after the end)")
        return self._sim

    def observation(self) -> np.ndarray:
        return self._require_pending().observation()

    def actor_input(self) -> np.ndarray:
        return self._require_pending().actor_input()

    def global_state(self) -> np.ndarray:
        return self._require_pending().global_state()

    def rule_features(self) -> np.ndarray:
        return self._require_pending().rule_features()

    def builtin_action(self, spec: str) -> int:
        """The action the built-in policy `spec` of the deciding agent (first-valid, last-valid, random:N, its §17
        rule) takes for the pending decision, played by the compiled core (ValueError with the Python reference,
        which plays no policies, or for a spec that is no such policy)."""
        backend = self._require_pending()
        if self.backend != "cpp":
            raise ValueError(f"built-in policies are played by the compiled core, not by the {self.backend} backend")
        return int(backend.builtin_action(spec))

    @property
    def tick(self) -> int:
        return self._sim.tick

    def snapshot(self) -> dict:
        return self._sim.snapshot()

    def record_events(self, on: bool = True) -> None:
        self._sim.set_event_recording(on)

    def drain_events(self) -> list[tuple[int, str, int, str, str]]:
        return self._sim.drain_events()


class _ReferenceVec:
    """The compiled VecSim's surface over N pure-Python backends (AOPE_SIM_BACKEND=python)."""

    def __init__(self, orders: OrderSet, n: int) -> None:
        dims = Dimensions(orders)
        self._sims = [ReferenceSim(*orders.backend_args()) for _ in range(n)]
        self.seeds = np.zeros(n, np.int64)
        self.agent = np.full(n, -1, np.int64)
        self.k = np.full(n, -1, np.int64)
        self.frame = np.full(n, -1, np.int64)
        self.conveyor = np.full(n, -1, np.int64)
        self.done = np.ones(n, bool)
        self.masks = np.zeros((n, dims.max_actions), np.int8)
        self.t_end = np.full(n, -1, np.int64)
        self.decisions = np.zeros((n, 4), np.int64)
        self.actor_inputs = np.zeros((n, dims.max_actor_input))
        self.global_states = np.zeros((n, dims.global_state))
        self.rule_features = np.zeros((n, dims.max_actions, 4))

    @property
    def all_done(self) -> bool:
        return bool(self.done.all())

    def reset(self, seeds: np.ndarray) -> None:
        self.seeds[:] = seeds
        self.t_end[:] = -1
        for i, sim in enumerate(self._sims):
            sim.reset(int(seeds[i]))
            self._publish(i)

    def step(self, actions: np.ndarray) -> None:
        if self.all_done:
            raise RuntimeError("every episode has ended: call reset(seeds)")
        running = np.flatnonzero(~self.done)
        for i in running:  # check every action first, so that a bad one leaves all episodes unchanged
            mask = self._sims[i].mask()
            if not (0 <= actions[i] < mask.size and mask[actions[i]]):
                raise ValueError(
                    f"episode {i} (seed {self.seeds[i]}): invalid action {int(actions[i])} for"
                    f" {AGENT_NAMES[self.agent[i]]} at k={self.k[i]}, valid: {np.flatnonzero(mask).tolist()}"
                )
        for i in running:
            self._sims[i].step(int(actions[i]))
            self._publish(i)

    def _publish(self, i: int) -> None:
        sim = self._sims[i]
        self.masks[i] = 0
        self.done[i] = sim.done
        if sim.done:
            self.agent[i] = self.k[i] = self.frame[i] = self.conveyor[i] = -1
            self.t_end[i] = sim.t_end
        else:
            self.agent[i], self.k[i], self.frame[i], self.conveyor[i] = sim.agent, sim.k, sim.frame, sim.conveyor
            mask = sim.mask()
            self.masks[i, : mask.size] = mask
        self.decisions[i] = sim.decision_counts

    def _fill(self, out: np.ndarray, build: str) -> np.ndarray:
        out[:] = 0
        for i in np.flatnonzero(~self.done):
            values = getattr(self._sims[i], build)()
            out[i][tuple(slice(0, n) for n in values.shape)] = values
        return out

    def fill_actor_inputs(self) -> np.ndarray:
        return self._fill(self.actor_inputs, "actor_input")

    def fill_global_states(self) -> np.ndarray:
        return self._fill(self.global_states, "global_state")

    def fill_rule_features(self) -> np.ndarray:
        return self._fill(self.rule_features, "rule_features")

    def snapshot(self, index: int) -> dict:
        return self._sims[index].snapshot()


class VecSimulator:
    """N episodes in lockstep. Every step applies one action to each running episode; the pending requests of
    all episodes are handed out together in arrays that live as long as the VecSimulator and are filled in place:

      seeds, agent, k, frame, conveyor   int64 [N]   (of the pending request; -1 once an episode is done)
      done                               bool  [N]
      masks                              int8  [N, max_actions]  (zero-padded beyond the agent's action count)
      t_end                              int64 [N]   (-1 until done)
      decisions                          int64 [N, 4]
    and on demand actor_inputs() [N, max_actor_input], global_states() [N, G], rule_features() [N, max_actions, 4],
    zero-padded, rows of finished episodes zero. The compiled backend releases the GIL while it steps.
    """

    def __init__(self, orders: OrderSet, n: int, backend: str | None = None) -> None:
        if n < 1:
            raise ValueError(f"VecSimulator needs at least one episode, got n={n}")
        self.orders = orders
        self.n = n
        self.backend = backend_name(backend)
        self.dims = Dimensions(orders)
        if self.backend == "cpp":
            self._impl = compiled.VecSim(*orders.backend_args(), n)
        else:
            self._impl = _ReferenceVec(orders, n)
        impl = self._impl
        self.seeds, self.agent, self.k, self.frame, self.conveyor = impl.seeds, impl.agent, impl.k, impl.frame, impl.conveyor
        self.done, self.masks, self.t_end, self.decisions = impl.done, impl.masks, impl.t_end, impl.decisions

    def reset(self, seeds: Sequence[int] | np.ndarray) -> None:
        seeds = np.asarray(seeds, dtype=np.int64)
        if seeds.shape != (self.n,):
            raise ValueError(f"reset needs {self.n} seeds, got shape {seeds.shape}")
        outside = seeds[(seeds < 0) | (seeds >= SEED_LIMIT)]
        if outside.size:
            raise ValueError(f"episode seeds must be integers in 0..{SEED_LIMIT - 1}, got {int(outside[0])}")
        self._impl.reset(seeds)

    def step(self, actions: Sequence[int] | np.ndarray) -> None:
        """Apply actions[i] to every running episode i (entries of finished episodes are ignored)."""
        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape != (self.n,):
            raise ValueError(f"step needs {self.n} actions, got shape {actions.shape}")
        if self.all_done:
            raise StepOrderError("every episode has ended: call reset(seeds)")
        try:
            self._impl.step(actions)
        except ValueError as error:
            raise InvalidActionError(str(error)) from None

    @property
    def all_done(self) -> bool:
        return bool(self._impl.all_done)

    def actor_inputs(self) -> np.ndarray:
        return self._impl.fill_actor_inputs()

    def global_states(self) -> np.ndarray:
        return self._impl.fill_global_states()

    def rule_features(self) -> np.ndarray:
        return self._impl.fill_rule_features()

    def snapshot(self, index: int) -> dict:
        return self._impl.snapshot(index)

"""The pure-Python reference simulator: AOPE_SPEC.md §1–§14 written for readability, tick by tick.

It is the reference the compiled core is checked against, and the fallback backend (AOPE_SIM_BACKEND=python).
The episode is one generator (`_episode`) that yields at every decision point and receives the action, so the
code reads in the order of the original's tick loop (FR → termination → PR2 → PR1 → PC) while the caller drives
it one decision at a time. Noise comes from CPython's `random.Random`, which *is* the generator of §20.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from aope_interfaces_py.agents import AGENT_NAMES, FRAME_SCALE, NO_CONVEYOR, AgentId

__all__ = ["ReferenceSim", "T_MAX", "X_END", "norm"]

T = TypeVar("T")

# --- layout constants (§3) ---
N_SLOTS = 4
N_CONVEYORS = 3
T_SWAP = 300
X_END = 82
SPEED_PX = 12
GRID_PX = 6
STORAGE_PX = 3600
T_PUT = 40
UNLOCKED = 256
N_CAROUSEL = 28
DWELL = 20
PLACE_POSITION = 26  # Q2: PR1 always places at conveyor 0's place position
PICK_POSITIONS = (8, 9, 11, 13)
PR1_PICK, PR1_PLACE, PR1_ROTATE, PR1_MOVE, PR1_START = 20, 20, 30, 50, 200
PR2_PICK, PR2_PLACE, PR2_ROTATE, PR2_MOVE = 10, 20, 20, 30
T_MAX = 200_000
SIGMA_S = 0.2
FPS = 10
CRITIC_BASE = 177


def norm(x: float) -> float:
    """Conveyor x → observation scale (§0)."""
    return (x + 21700) / 21700 * 20 - 10


def entry_x(location: int) -> int:
    return X_END - STORAGE_PX * (location + 1)


@dataclass
class _Box:
    ship: int
    unsorted: dict[int, int]
    completed: bool = False
    swap_timer: int = 0


@dataclass
class _Conveyor:
    items: list[list[int]] = field(default_factory=list)
    """[x, type] pairs, head (largest x) first."""
    loading_type: int = -1
    put_countdown: int = 0
    lock_x: int = UNLOCKED
    n_picked: int = 0
    """Items that left at the head so far: item i (head first) is the conveyor's item n_picked + i."""


@dataclass
class _Robot:
    start_countdown: int
    started: bool = False
    pos: int = 0
    dir: int = 2
    flags: list[str] = field(default_factory=lambda: ["free"])
    w_move: int = 0
    w_rot: int = 0
    w_pick: int = 0
    w_place: int = 0

    def replace(self, old: str, new: str) -> None:
        self.flags[self.flags.index(old)] = new

    def tick_timers(self) -> bool:
        """§8.2 A / §10.2 A; True when both move and rotation have just run out (a flag must be added)."""
        if self.w_move > 0 or self.w_rot > 0:
            if self.w_move > 0:
                self.w_move -= 1
                if self.w_move == 0:
                    self.flags.remove("moving")
            if self.w_rot > 0:
                self.w_rot -= 1
                if self.w_rot == 0:
                    if "rotating1" in self.flags:
                        self.flags.remove("rotating1")
                        self.dir = 3
                    else:
                        self.flags.remove("rotating2")
                        self.dir = 2
            return self.w_move == 0 and self.w_rot == 0
        if self.w_pick > 0:
            self.w_pick -= 1
        elif self.w_place > 0:
            self.w_place -= 1
        return False

    def go_to(self, target: int, step_ticks: int) -> bool:
        """Start moving to `target` (pos shows the target at once); False when already there."""
        if self.pos == target:
            return False
        self.flags.append("moving")
        self.w_move = step_ticks * abs(target - self.pos)
        self.pos = target
        return True


class _ReadOnly(Generic[T]):
    """A Backend property that shows one attribute of the episode state as it is, read-only like a property."""

    def __init__(self, attribute: str) -> None:
        self.attribute = attribute

    def __get__(self, sim: ReferenceSim, owner: type) -> T:
        return getattr(sim, self.attribute)

    def __set__(self, sim: ReferenceSim, value: object) -> None:
        raise AttributeError(f"read-only ({self.attribute}): the episode state changes through reset() and step()")


class ReferenceSim:
    """Backend protocol of aope_sim_node.sim.contract, in pure Python."""

    def __init__(self, ship_types: list[list[int]], ship_counts: list[list[int]], type_locations: list[int]) -> None:
        self.n_ship = len(ship_types)
        self.n_type = len(type_locations)
        self._need = [dict(zip(types, counts)) for types, counts in zip(ship_types, ship_counts)]
        self._ship_items = [sum(counts) for counts in ship_counts]
        self._ship_lines = [len(types) for types in ship_types]
        self._loc = list(type_locations)
        self._entry = [entry_x(loc) for loc in self._loc]
        self._n_actions = (self.n_ship, self.n_type, N_CONVEYORS, N_SLOTS)
        self._episode_gen: Generator[None, int, None] | None = None
        self._done = False
        self._recording = False
        self._events: list[tuple[int, str, int, str, str]] = []
        self._status: dict[tuple[str, int], tuple[str, str]] = {}
        self.tick_observer: Callable[[ReferenceSim], None] | None = None
        """Called at the end of every tick (and in the terminal tick); for invariant checks and renderers."""

    # ------------------------------------------------------------------ Backend API
    def reset(self, seed: int) -> None:
        self._rng = random.Random(seed)
        self.t = 0
        self._phase = 0
        self._unallocated = list(range(self.n_ship))
        self._boxes: list[_Box] = []
        self._backlog: dict[int, int] = {}
        self._loading: list[list[int]] = []  # batches [type, remaining] in loading_list order
        self._n_conv = 0
        self._rotc: dict[int, int] = {}
        self._n_rot = 0
        self._n_sorted = 0
        self._ever_rot = False
        self._ever_conv = False
        self._loading_now: list[int] = []
        self._conveyors = [_Conveyor() for _ in range(N_CONVEYORS)]
        self._carousel: list[int] = [-1] * N_CAROUSEL
        self._pr1 = _Robot(start_countdown=PR1_START)
        self._pr1_scheduled = False
        self._pr1_held: list[int] = []
        self._pr2 = _Robot(start_countdown=0)
        self._pr2_target = 0
        self._pr2_held = -1
        self._masks = [
            np.ones(self.n_ship, np.int8),
            np.zeros(self.n_type, np.int8),
            np.ones(N_CONVEYORS, np.int8),
            np.zeros(N_SLOTS, np.int8),
        ]
        self._counts = [0, 0, 0, 0]
        self._k = -1
        self._t_end = -1
        self._done = False
        self._events = []
        self._status = {}
        self._episode_gen = self._episode()
        next(self._episode_gen)  # runs to the first reset decision

    done = _ReadOnly[bool]("_done")
    k = _ReadOnly[int]("_k")
    conveyor = _ReadOnly[int]("_conv_id")
    frame = _ReadOnly[int]("_frame")
    tick = _ReadOnly[int]("t")
    t_end = _ReadOnly[int]("_t_end")

    @property
    def agent(self) -> int:
        return int(self._agent)

    @property
    def decision_counts(self) -> tuple[int, int, int, int]:
        return tuple(self._counts)  # type: ignore[return-value]

    def mask(self) -> np.ndarray:
        self._require_pending()
        return self._masks[self._agent].copy()

    def step(self, action: int) -> bool:
        self._require_pending()
        n = self._n_actions[self._agent]
        if not isinstance(action, (int, np.integer)) or not 0 <= int(action) < n:
            raise ValueError(
                f"invalid action {action!r} for {AGENT_NAMES[self._agent]} at k={self._k}, tick {self.t}:"
                f" expected an integer in 0..{n - 1}"
            )
        if not self._masks[self._agent][int(action)]:
            raise ValueError(
                f"invalid action {int(action)} for {AGENT_NAMES[self._agent]} at k={self._k}, tick {self.t}:"
                f" masked out (valid: {np.flatnonzero(self._masks[self._agent]).tolist()})"
            )
        try:
            self._episode_gen.send(int(action))  # type: ignore[union-attr]
        except StopIteration:
            self._done = True
        return self._done

    def set_event_recording(self, on: bool) -> None:
        self._recording = bool(on)

    def drain_events(self) -> list[tuple[int, str, int, str, str]]:
        events, self._events = self._events, []
        return events

    def _require_pending(self) -> None:
        if self._episode_gen is None:
            raise RuntimeError("no episode: call reset(seed) first")
        if self._done:
            raise RuntimeError("the episode has ended: call reset(seed) for a new one")

    # ------------------------------------------------------------------ episode loop
    def _decide(self, agent: AgentId, frame: int, conveyor: int = NO_CONVEYOR) -> None:
        self._k += 1
        self._agent = agent
        self._frame = frame
        self._conv_id = conveyor
        self._counts[agent] += 1

    def _episode(self) -> Generator[None, int, None]:
        for slot in range(N_SLOTS):  # §1: four reset decisions at frames 0..3, physical time 0
            self._decide(AgentId.FR, frame=slot)
            self._allocate((yield), slot)
        self.t = N_SLOTS
        while True:
            if self.t >= T_MAX:
                raise RuntimeError(f"episode reached the safety cap of {T_MAX} ticks without ending (§1, Q26)")
            self._phase = (self.t % (N_CAROUSEL * DWELL)) // DWELL
            n_finished = 0
            for slot in range(N_SLOTS):  # §6.1 FR phase
                box = self._boxes[slot]
                if box.swap_timer > 0:
                    box.swap_timer -= 1
                elif box.completed:
                    if not self._unallocated:
                        n_finished += 1
                    else:
                        self._decide(AgentId.FR, frame=self.t)
                        self._allocate((yield), slot)
            if n_finished == N_SLOTS:
                self._t_end = self.t
                self._end_of_tick()
                return
            yield from self._pr2_phase()
            yield from self._pr1_phase()
            yield from self._pc_phase()
            self._end_of_tick()
            self.t += 1

    def _allocate(self, ship: int, slot: int) -> None:
        self._masks[0][ship] = 0
        self._unallocated.remove(ship)
        for item_type, count in self._need[ship].items():
            self._backlog[item_type] = self._backlog.get(item_type, 0) + count
        box = _Box(ship, dict(self._need[ship]))
        if slot < len(self._boxes):
            self._boxes[slot] = box
        else:
            self._boxes.append(box)

    def _place_ticks(self, nominal: int) -> int:
        ticks = int(nominal + self._rng.normalvariate(0.0, SIGMA_S) * FPS)
        return ticks if ticks > 0 else nominal

    # ------------------------------------------------------------------ PR2 (§10)
    def _pr2_candidates(self) -> list[int]:
        return [
            b
            for b, box in enumerate(self._boxes)
            if not box.completed and any(t in self._rotc for t in box.unsorted)
        ]

    def _pr2_decide(self, candidates: list[int]) -> None:
        self._masks[3][:] = 0
        self._masks[3][candidates] = 1
        self._decide(AgentId.PR2, frame=self.t)

    def _pr2_phase(self) -> Generator[None, int, None]:
        robot = self._pr2
        if not robot.started:
            if robot.start_countdown > 0:
                robot.start_countdown -= 1
            if robot.start_countdown == 0 and any(t >= 0 for t in self._carousel):
                robot.started = True
            return
        if robot.tick_timers():
            robot.flags.append("can_place" if robot.dir == 3 else ("free" if self._pr2_target < 0 else "can_pick"))
        flags = robot.flags
        if "free" in flags:
            target = -1
            if self._ever_rot:
                candidates = self._pr2_candidates()
                if candidates:
                    self._pr2_decide(candidates)
                    target = yield
            if target >= 0:
                flags.remove("free")
                if not robot.go_to(target, PR2_MOVE):
                    flags.append("can_pick")
            self._pr2_target = target
        elif "can_pick" in flags:
            box = self._boxes[robot.pos]
            if not box.unsorted:
                robot.replace("can_pick", "free")
            else:
                slot = (PICK_POSITIONS[robot.pos] - self._phase) % N_CAROUSEL
                item_type = self._carousel[slot]
                if item_type >= 0 and item_type in box.unsorted:
                    robot.replace("can_pick", "picking")
                    robot.w_pick = PR2_PICK
                    self._pr2_held = item_type
                    self._carousel[slot] = -1
                    self._take_from_carousel(item_type)
        elif "picking" in flags and robot.w_pick == 0:
            robot.replace("picking", "rotating1")
            robot.w_rot = PR2_ROTATE
            robot.dir = 0
        elif "can_place" in flags:
            robot.replace("can_place", "placing")
            robot.w_place = self._place_ticks(PR2_PLACE)
        elif "placing" in flags and robot.w_place == 0:
            self._sort_into_box(robot.pos)
            robot.replace("placing", "rotating2")
            robot.w_rot = PR2_ROTATE
            robot.dir = 1
            candidates = self._pr2_candidates()
            if candidates:
                self._pr2_decide(candidates)
                target = yield
                self._pr2_target = target
                robot.go_to(target, PR2_MOVE)
            else:
                self._pr2_target = -1

    def _take_from_carousel(self, item_type: int) -> None:
        self._rotc[item_type] -= 1
        if self._rotc[item_type] == 0:
            del self._rotc[item_type]
        self._n_rot -= 1

    def _sort_into_box(self, slot: int) -> None:
        box = self._boxes[slot]
        item_type = self._pr2_held
        self._pr2_held = -1
        self._n_sorted += 1
        box.unsorted[item_type] -= 1
        if box.unsorted[item_type] == 0:
            del box.unsorted[item_type]
        if not box.unsorted:
            box.completed = True
            box.swap_timer = T_SWAP

    # ------------------------------------------------------------------ PR1 (§8)
    def _pr1_decide(self) -> None:
        for c, conveyor in enumerate(self._conveyors):
            self._masks[2][c] = 1 if conveyor.items else 0
        self._decide(AgentId.PR1, frame=self.t)

    def _pr1_phase(self) -> Generator[None, int, None]:
        robot = self._pr1
        if not robot.started:
            robot.start_countdown -= 1
            if robot.start_countdown == 0:
                robot.started = True
            return
        if robot.tick_timers():
            robot.flags.append("can_place" if robot.dir == 3 else ("can_pick" if self._pr1_scheduled else "free"))
        flags = robot.flags
        conveyor = self._conveyors[robot.pos]
        if "free" in flags and not self._pr1_scheduled:
            if self._n_conv > 0:
                self._pr1_decide()
                target = yield
                flags.remove("free")
                self._pr1_scheduled = True
                if not robot.go_to(target, PR1_MOVE):
                    flags.append("can_pick")
        elif "can_pick" in flags:
            if conveyor.items and conveyor.items[0][0] == X_END:
                robot.replace("can_pick", "picking")
                robot.w_pick = PR1_PICK
                self._pr1_held.append(conveyor.items[0][1])
            elif not self._pr1_scheduled:
                robot.replace("can_pick", "free")
        elif "picking" in flags and robot.w_pick == 0:
            robot.replace("picking", "rotating1")
            robot.w_rot = PR1_ROTATE
            robot.dir = 0
            del conveyor.items[0]  # the picked item leaves the conveyor at the end of the pick
            conveyor.n_picked += 1
            self._n_conv -= 1
        elif "can_place" in flags and self._carousel[(PLACE_POSITION - self._phase) % N_CAROUSEL] < 0:
            robot.replace("can_place", "placing")
            robot.w_place = self._place_ticks(PR1_PLACE)
            self._carousel[(PLACE_POSITION - self._phase) % N_CAROUSEL] = self._pr1_held[0]  # reserved at the start
        elif "placing" in flags and robot.w_place == 0:
            placed = self._pr1_held.pop(0)
            self._rotc[placed] = self._rotc.get(placed, 0) + 1
            self._n_rot += 1
            self._ever_rot = True
            robot.replace("placing", "rotating2")
            robot.w_rot = PR1_ROTATE
            robot.dir = 1
            self._pr1_scheduled = False
            # Q3: decide at once if this conveyor is empty or its head has the placed type
            if (not conveyor.items or conveyor.items[0][1] == placed) and self._n_conv > 0:
                self._pr1_decide()
                target = yield
                self._pr1_scheduled = True
                robot.go_to(target, PR1_MOVE)

    # ------------------------------------------------------------------ PC (§7)
    def _pc_phase(self) -> Generator[None, int, None]:
        if self._ever_conv:
            for conveyor in self._conveyors:
                if conveyor.items:
                    self._move(conveyor)
        self._loading_now = []
        for conveyor in self._conveyors:
            self._load(conveyor)
        for c, conveyor in enumerate(self._conveyors):
            if conveyor.loading_type >= 0 or conveyor.put_countdown != 0 or not self._backlog:
                continue
            candidates = [t for t in self._backlog if t not in self._loading_now]
            if not candidates:
                continue
            self._masks[1][:] = 0
            self._masks[1][candidates] = 1
            self._decide(AgentId.PC, frame=self.t, conveyor=c)
            chosen = yield
            conveyor.loading_type = chosen
            self._loading.append([chosen, self._backlog.pop(chosen)])

    @staticmethod
    def _move(conveyor: _Conveyor) -> None:
        lock = conveyor.lock_x
        taken: set[int] = set()
        for item in conveyor.items:
            x = item[0]
            if x != X_END:
                x1 = x + SPEED_PX
                if x1 > X_END or x1 in taken or x < lock <= x1:
                    x2 = x + GRID_PX
                    if x2 <= X_END and not (x < lock <= x2) and x2 not in taken:
                        item[0] = x2
                else:
                    item[0] = x1
            taken.add(item[0])

    def _load(self, conveyor: _Conveyor) -> None:
        if conveyor.put_countdown > 0:
            conveyor.put_countdown -= 1
        if conveyor.loading_type < 0:
            return
        item_type = conveyor.loading_type
        self._loading_now.append(item_type)
        if conveyor.put_countdown > 0:
            return
        xe = self._entry[item_type]
        if conveyor.items and conveyor.items[-1][0] <= xe:
            return  # an item at or upstream of the entry point blocks loading (§7.3 step 6)
        conveyor.items.append([xe, item_type])
        if conveyor.lock_x == UNLOCKED:
            conveyor.lock_x = xe
        batch = next(b for b in self._loading if b[0] == item_type)
        batch[1] -= 1
        self._n_conv += 1
        self._ever_conv = True
        jitter = int(self._rng.normalvariate(0.0, SIGMA_S) * FPS)
        conveyor.put_countdown = T_PUT + jitter if T_PUT + jitter > 0 else T_PUT
        if batch[1] == 0:
            self._loading.remove(batch)
            conveyor.loading_type = -1
            conveyor.lock_x = UNLOCKED
            self._rng.normalvariate(0.0, SIGMA_S)  # Q1: the dead changeover interval still draws

    # ------------------------------------------------------------------ observations (§14)
    def observation(self) -> np.ndarray:
        self._require_pending()
        builders = (self._fr_obs, self._pc_obs, self._pr1_obs, self._pr2_obs)
        return np.asarray(builders[self._agent](), dtype=np.float64)

    def actor_input(self) -> np.ndarray:
        obs = self.observation()
        return np.concatenate([obs, self._masks[self._agent].astype(np.float64), [self._frame / FRAME_SCALE]])

    def _fr_obs(self) -> list[float]:
        box_types: set[int] = set()
        box_pieces = 0
        for box in self._boxes:
            box_types.update(box.unsorted)
            box_pieces += sum(box.unsorted.values())
        return [
            len(box_types),
            box_pieces,
            len(self._backlog),
            sum(self._backlog.values()),
            len(self._unallocated) / 5,
            sum(self._ship_lines[s] for s in self._unallocated) / 20,
            sum(self._ship_items[s] for s in self._unallocated) / 20,
        ]

    def _conveyor_extent(self) -> list[float]:
        values: list[float] = []
        for conveyor in self._conveyors:
            if conveyor.items:
                values += [norm(conveyor.items[-1][0]), norm(conveyor.items[0][0]), len(conveyor.items)]
            else:
                values += [0, 0, 0]
        return values

    def _backlog_by_location(self, excluded: list[int]) -> list[float]:
        pieces = [0] * 6
        for item_type, count in self._backlog.items():
            if item_type not in excluded:
                pieces[self._loc[item_type]] += count
        values: list[float] = []
        for count in pieces:
            values += [count, 1] if count > 0 else [0, 0]  # Q6: "types per location" is always 1
        return values

    def _other_batches(self, blanked: int) -> list[float]:
        values: list[float] = []
        for j, conveyor in enumerate(self._conveyors):
            if j == blanked or conveyor.loading_type < 0:
                values += [0, 0]
            else:
                # Q7: the location is that of the first element of the global loading list
                values += [self._loc[self._loading[0][0]], self._batch_remaining(conveyor.loading_type)]
        return values

    def _batch_remaining(self, item_type: int) -> int:
        return next((b[1] for b in self._loading if b[0] == item_type), 0)

    def _pc_obs(self) -> list[float]:
        return (
            [self._conv_id]
            + self._conveyor_extent()
            + self._backlog_by_location(self._loading_now)
            + self._other_batches(self._conv_id)
        )

    def _head_runs(self) -> list[float]:
        values: list[float] = []
        for conveyor in self._conveyors:
            if not conveyor.items:
                values += [-20, 0, -20, 0]
                continue
            head_type = conveyor.items[0][1]
            run = 0
            for _, item_type in conveyor.items:
                if item_type != head_type:
                    break
                run += 1
            values += [norm(conveyor.items[0][0]), run, norm(conveyor.items[-1][0]), len(conveyor.items) - run]
        return values

    def _pr1_core(self) -> list[float]:
        values: list[float] = [self._pr1.pos, self._pr1.dir, self._n_rot] + self._head_runs()
        for conveyor in self._conveyors:
            if conveyor.loading_type >= 0:
                values += [norm(conveyor.lock_x), self._batch_remaining(conveyor.loading_type)]
            else:
                values += [-10, 0]
        return values

    def _current_loading_types(self) -> list[int]:
        return [c.loading_type for c in self._conveyors if c.loading_type >= 0]

    def _pr1_obs(self) -> list[float]:
        pieces = [0] * 6
        loading_types = self._current_loading_types()
        for item_type, count in self._backlog.items():
            if item_type not in loading_types:
                pieces[self._loc[item_type]] += count
        return self._pr1_core() + pieces

    def _pr2_header(self) -> list[float]:
        return [(self._n_sorted - 100) / 20, self._pr2.pos * 2 - 4, self._pr2.dir * 2 - 4]

    def _carousel_by_position(self) -> list[int]:
        return [self._carousel[(p - self._phase) % N_CAROUSEL] for p in range(N_CAROUSEL)]

    def _pr2_blocks(self, hit: float) -> list[float]:
        candidates = self._pr2_candidates()
        positions = self._carousel_by_position()
        values: list[float] = []
        for b, box in enumerate(self._boxes):
            if b in candidates:
                values += [hit if t >= 0 and t in box.unsorted else -hit for t in positions]
            else:
                values += [-1] * N_CAROUSEL
            values.append(sum(box.unsorted.values()))
        return values

    def _pr2_obs(self) -> list[float]:
        return self._pr2_header() + self._pr2_blocks(1)

    def global_state(self) -> np.ndarray:
        """The critic input of §14.5, with quirks Q7–Q11."""
        self._require_pending()
        header = [self._conv_id, int(self._agent), self.t / FRAME_SCALE]
        masks = np.concatenate(self._masks).astype(np.float64).tolist()
        if self._backlog:
            pc = self._conveyor_extent() + self._backlog_by_location(self._current_loading_types())
            pc += self._other_batches(blanked=2)  # Q8: a stale loop index always blanks conveyor 2
        else:
            pc = [0] * 27  # Q9
        if len(self._boxes) < N_SLOTS:
            pr2 = ([-1] * N_CAROUSEL + [0]) * N_SLOTS
        elif not self._ever_rot:
            pr2 = ([-5] * N_CAROUSEL + [0]) * N_SLOTS
        else:
            pr2 = self._pr2_blocks(5)  # Q10
        state = header + masks + self._fr_obs() + pc + self._pr1_core() + self._pr2_header() + pr2
        return np.asarray(state, dtype=np.float64)

    # ------------------------------------------------------------------ rule features (§17)
    def rule_features(self) -> np.ndarray:
        self._require_pending()
        mask = self._masks[self._agent]
        if self._agent == AgentId.FR:
            open_types = {t for box in self._boxes if not box.completed for t in box.unsorted}
            table = np.zeros((self.n_ship, 4))
            for s in np.flatnonzero(mask):
                shared = sum(1 for t in self._need[s] if t in open_types)
                table[s] = [self._ship_items[s], self._ship_lines[s], shared, self._ship_lines[s] - shared]
        elif self._agent == AgentId.PC:
            table = np.zeros((self.n_type, 2))
            for t in np.flatnonzero(mask):
                table[t] = [self._backlog.get(int(t), 0), STORAGE_PX * (self._loc[t] + 1)]
        elif self._agent == AgentId.PR1:
            table = np.zeros((N_CONVEYORS, 2))
            for c in np.flatnonzero(mask):
                items = self._conveyors[c].items
                run = 0
                for _, item_type in items:
                    if item_type != items[0][1]:
                        break
                    run += 1
                table[c] = [run, X_END - items[0][0]]
        else:
            table = np.zeros((N_SLOTS, 2))
            for b in np.flatnonzero(mask):
                table[b] = [sum(self._boxes[b].unsorted.values()), abs(int(b) - self._pr2.pos)]
        return table

    # ------------------------------------------------------------------ pictures: snapshot and events
    def snapshot(self) -> dict:
        """The whole state, for drawing (layout documented in aope_sim_node.sim.simulator.Simulator.snapshot)."""
        if self._episode_gen is None:
            raise RuntimeError("no episode: call reset(seed) first")

        def robot(r: _Robot) -> dict:
            return {
                "started": r.started,
                "pos": r.pos,
                "dir": r.dir,
                "flags": list(r.flags),
                "w_move": r.w_move,
                "w_rot": r.w_rot,
                "w_pick": r.w_pick,
                "w_place": r.w_place,
            }

        return {
            "t": self.t,
            "phase": self._phase,
            "conveyors": [
                {
                    "items": [list(item) for item in c.items],
                    "loading_type": c.loading_type,
                    "put_countdown": c.put_countdown,
                    "lock_x": c.lock_x,
                    "n_loading": self._batch_remaining(c.loading_type) if c.loading_type >= 0 else 0,
                    "n_picked": c.n_picked,
                }
                for c in self._conveyors
            ],
            "carousel": list(self._carousel),
            "boxes": [
                {
                    "ship": b.ship,
                    "unsorted": [[t, n] for t, n in b.unsorted.items()],
                    "completed": b.completed,
                    "swap_timer": b.swap_timer,
                }
                for b in self._boxes
            ],
            "pr1": robot(self._pr1) | {"scheduled": self._pr1_scheduled, "held": list(self._pr1_held)},
            "pr2": robot(self._pr2) | {"target": self._pr2_target, "held": self._pr2_held},
            "n_backlog": sum(self._backlog.values()),
            "n_loading": sum(b[1] for b in self._loading),
            "n_conv": self._n_conv,
            "n_rot": self._n_rot,
            "n_sorted": self._n_sorted,
            "n_alloc": self.n_ship - len(self._unallocated),
        }

    def _unit_statuses(self) -> list[tuple[str, int, str, str]]:
        statuses: list[tuple[str, int, str, str]] = []
        for slot, box in enumerate(self._boxes):
            if box.swap_timer > 0:
                statuses.append(("FR", slot, "swapping", "box swap"))
            else:
                statuses.append(("FR", slot, "working" if not box.completed else "idle", ""))
        for c, conveyor in enumerate(self._conveyors):
            if conveyor.loading_type >= 0:
                blocked = (
                    conveyor.put_countdown == 0
                    and conveyor.items
                    and conveyor.items[-1][0] <= self._entry[conveyor.loading_type]
                )
                statuses.append(("PC", c, "blocked", "upstream item") if blocked else ("PC", c, "loading", ""))
            else:
                statuses.append(("PC", c, "working" if conveyor.items else "idle", ""))
        pr1, pr2 = self._pr1, self._pr2
        pick_conveyor = self._conveyors[pr1.pos]
        if not pr1.started:
            statuses.append(("PR1", 0, "idle", "not started"))
        elif "can_pick" in pr1.flags and not (pick_conveyor.items and pick_conveyor.items[0][0] == X_END):
            statuses.append(("PR1", 0, "waiting", "pick point"))
        elif "can_place" in pr1.flags and self._carousel[(PLACE_POSITION - self._phase) % N_CAROUSEL] >= 0:
            statuses.append(("PR1", 0, "waiting", "carousel"))
        else:
            statuses.append(("PR1", 0, "idle" if "free" in pr1.flags else "working", ""))
        if not pr2.started:
            statuses.append(("PR2", 0, "idle", "not started"))
        elif "can_pick" in pr2.flags and not self._needed_at_pick_point():
            statuses.append(("PR2", 0, "waiting", "carousel"))
        else:
            statuses.append(("PR2", 0, "idle" if "free" in pr2.flags else "working", ""))
        return statuses

    def _needed_at_pick_point(self) -> bool:
        box = self._boxes[self._pr2.pos]
        item_type = self._carousel[(PICK_POSITIONS[self._pr2.pos] - self._phase) % N_CAROUSEL]
        return item_type >= 0 and item_type in box.unsorted

    def _end_of_tick(self) -> None:
        if self.tick_observer is not None:
            self.tick_observer(self)
        if not self._recording:
            return
        for process, index, status, reason in self._unit_statuses():
            if self._status.get((process, index)) != (status, reason):
                self._status[(process, index)] = (status, reason)
                self._events.append((self.t, process, index, status, reason))

"""The simulator against the original: public traces, §19.2 end ticks, §12 timeline, §21 invariants, API rules.

Every test runs on both backends (the compiled core and the pure-Python reference) where it applies.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.contract import DecisionRequest, EpisodeEnd, InvalidActionError, StepOrderError
from aope_sim_node.sim.simulator import Simulator, VecSimulator
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.reference import ReferenceSim
from conftest import INDEX_POLICY_ROWS, TRACE_FILES, random_action, read_trace

BACKENDS = ["cpp", "python"]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("trace", TRACE_FILES, ids=[p.name.split(".")[0] for p in TRACE_FILES])
def test_public_trace_reproduced(trace: Path, backend: str) -> None:
    header, decisions, end = read_trace(trace)
    sim = Simulator(load_orders(header["dataset"]), backend)
    request = sim.reset(header["seed"])
    for line in decisions:
        assert isinstance(request, DecisionRequest), f"episode ended early, before k={line['k']}"
        where = f"k={line['k']}"
        assert (request.k, request.agent_name, request.frame) == (line["k"], line["agent"], line["frame"]), where
        assert request.mask.tolist() == line["mask"], where
        np.testing.assert_allclose(sim.actor_input(), line["actor_input"], rtol=0, atol=1e-9, err_msg=where)
        np.testing.assert_allclose(sim.global_state(), line["global_state"], rtol=0, atol=1e-9, err_msg=where)
        request = sim.step(line["action"])
    assert isinstance(request, EpisodeEnd)
    assert request.t_end == end["t_end"] and request.makespan_s == end["makespan_s"]
    assert request.decisions == end["decisions"]


def run_index_policy(sim: Simulator, seed: int, highest: bool) -> EpisodeEnd:
    request = sim.reset(seed)
    while isinstance(request, DecisionRequest):
        valid = np.flatnonzero(request.mask)
        request = sim.step(int(valid[-1] if highest else valid[0]))
    return request


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("row", INDEX_POLICY_ROWS, ids=[f"{r['orders']}-{r['policy']}" for r in INDEX_POLICY_ROWS])
def test_end_ticks_of_index_policies(row: dict, backend: str) -> None:
    """§19.2 (tests/data/spec_end_ticks.json): lowest / highest valid index, driven from Python."""
    sim = Simulator(load_orders(row["orders"]), backend)
    for seed, t_end, count in zip(row["seeds"], row["t_end"], row["decisions"], strict=True):
        end = run_index_policy(sim, seed, highest=row["policy"] == "last-valid")
        assert end.t_end == t_end, f"seed {seed}"
        assert list(end.decisions.values()) == count, f"seed {seed}"


@pytest.mark.parametrize("backend", BACKENDS)
def test_timeline_of_the_first_420_ticks(lm: OrderSet, backend: str) -> None:
    """AOPE_SPEC.md §12: the first 14 decisions and the event ticks of LM, seed 1, lowest valid index."""
    sim = Simulator(lm, backend)
    sim.record_events(True)
    request = sim.reset(1)
    first: list[tuple[int, int, int]] = []
    snapshots: dict[int, dict] = {}
    while isinstance(request, DecisionRequest) and request.frame <= 420:
        action = int(np.flatnonzero(request.mask)[0])
        first.append((int(request.agent), request.frame, action))
        snapshots.setdefault(request.frame, sim.snapshot())
        request = sim.step(action)
    assert first[:14] == [
        (0, 0, 0), (0, 1, 1), (0, 2, 2), (0, 3, 3), (1, 4, 0), (1, 4, 1), (1, 4, 2),
        (1, 86, 3), (1, 87, 4), (1, 127, 5), (2, 204, 0), (1, 210, 6), (2, 378, 0), (3, 379, 0),
    ]
    events = [e for e in sim.drain_events() if e[0] <= 420]
    changes = {(process, index, status, reason): tick for tick, process, index, status, reason in reversed(events)}
    assert changes[("PR1", 0, "idle", "")] == 203  # PR1 starts at 203, no action in that tick
    assert changes[("PR2", 0, "idle", "")] == 357  # PR2 starts the tick after PR1's first place begins
    assert changes[("PC", 1, "blocked", "upstream item")] == 87  # I0012 waits behind the far I0002 items
    assert changes[("PC", 2, "blocked", "upstream item")] == 86
    assert changes[("PR1", 0, "waiting", "pick point")] == 204
    # a snapshot is taken before the pending action: at 87, conveyor 2 holds I0006 (type 3) but cannot put it
    blocked = snapshots[87]["conveyors"][2]
    assert blocked["loading_type"] == 3 and blocked["lock_x"] == 256 and blocked["n_loading"] > 0
    assert snapshots[378]["pr1"]["dir"] == 1 and snapshots[379]["pr2"]["started"]


def check_invariants(sim: ReferenceSim) -> None:
    """AOPE_SPEC.md §21.5, on the whole state at the end of a tick."""
    snap = sim.snapshot()
    wanted = sum(n for box in snap["boxes"] if not box["completed"] for _, n in box["unsorted"])
    pr1_held = len(snap["pr1"]["held"])
    # during its pick PR1 already holds the type while the item still stands on the conveyor (§8.2 B.2)
    pr1_in_hand = 0 if "picking" in snap["pr1"]["flags"] else pr1_held
    in_pipeline = snap["n_backlog"] + snap["n_loading"] + snap["n_conv"] + pr1_in_hand + snap["n_rot"]
    in_pipeline += snap["pr2"]["held"] >= 0
    assert in_pipeline == wanted, f"tick {snap['t']}: item conservation"
    for conveyor in snap["conveyors"]:
        xs = [x for x, _ in conveyor["items"]]
        assert len(xs) == len(set(xs)) and xs == sorted(xs, reverse=True), f"tick {snap['t']}: conveyor order"
        assert all((82 - x) % 6 == 0 and 0 <= 82 - x <= 21600 for x in xs), f"tick {snap['t']}: grid"
    assert sum(t >= 0 for t in snap["carousel"]) <= 28
    assert pr1_held <= 1
    reserved = sum(t >= 0 for t in snap["carousel"])
    assert reserved == snap["n_rot"] + (1 if "placing" in snap["pr1"]["flags"] else 0), f"tick {snap['t']}: carousel"


@pytest.mark.parametrize("spec", ["LM", "HM", "generated:high-mix:3"])
def test_invariants_hold_every_tick(spec: str) -> None:
    orders = load_orders(spec)
    sim = ReferenceSim(*orders.backend_args())
    ticks: list[int] = []

    def observe(s: ReferenceSim) -> None:
        check_invariants(s)
        ticks.append(s.tick)

    sim.tick_observer = observe
    sim.reset(11)
    while not sim.done:
        if sim.agent == AgentId.FR:
            assert int(sim.mask().sum()) == orders.n_ship - sim.snapshot()["n_alloc"]
        sim.step(random_action(sim.mask(), 11, sim.agent, sim.k))
    assert ticks == list(range(4, sim.t_end + 1))
    assert sim.decision_counts[0] == orders.n_ship
    assert sim.decision_counts[2] == sim.decision_counts[3] == orders.n_items


@pytest.mark.parametrize("spec", ["LM", "HM", "generated:low-mix:4", "generated:high-mix:5"])
def test_backends_agree_on_random_episodes(spec: str) -> None:
    orders = load_orders(spec)
    cpp, py = Simulator(orders, "cpp"), Simulator(orders, "python")
    for seed in (21, 22):
        for sim in (cpp, py):
            sim.record_events(True)
        a, b = cpp.reset(seed), py.reset(seed)
        while isinstance(a, DecisionRequest):
            assert isinstance(b, DecisionRequest)
            where = f"{spec} seed {seed} k={a.k}"
            assert (a.k, a.agent, a.conveyor, a.frame) == (b.k, b.agent, b.conveyor, b.frame), where
            assert a.mask.tolist() == b.mask.tolist(), where
            for name in ("observation", "actor_input", "global_state", "rule_features"):
                np.testing.assert_allclose(getattr(cpp, name)(), getattr(py, name)(), rtol=0, atol=1e-12, err_msg=where)
            assert cpp.snapshot() == py.snapshot(), where
            action = random_action(a.mask, seed, a.agent, a.k)
            a, b = cpp.step(action), py.step(action)
        assert a == b
        assert cpp.drain_events() == py.drain_events()


@pytest.mark.parametrize("backend", BACKENDS)
def test_vectorised_form_equals_single_episodes(lm: OrderSet, backend: str) -> None:
    seeds = [5, 6, 7]
    vec = VecSimulator(lm, len(seeds), backend)
    vec.reset(seeds)
    singles = [Simulator(lm, backend) for _ in seeds]
    requests = [s.reset(seed) for s, seed in zip(singles, seeds)]
    while not vec.all_done:
        inputs, states = vec.actor_inputs(), vec.global_states()
        actions = np.zeros(len(seeds), np.int64)
        for i, (sim, request) in enumerate(zip(singles, requests)):
            if isinstance(request, EpisodeEnd):
                assert vec.done[i] and vec.t_end[i] == request.t_end
                continue
            assert (vec.agent[i], vec.k[i], vec.frame[i], vec.conveyor[i]) == (
                request.agent, request.k, request.frame, request.conveyor)
            n = request.mask.size
            assert vec.masks[i, :n].tolist() == request.mask.tolist() and not vec.masks[i, n:].any()
            x = sim.actor_input()
            np.testing.assert_array_equal(inputs[i, : x.size], x)
            np.testing.assert_array_equal(states[i], sim.global_state())
            actions[i] = random_action(request.mask, seeds[i], request.agent, request.k)
            requests[i] = sim.step(int(actions[i]))
        vec.step(actions)
    for i, request in enumerate(requests):
        assert isinstance(request, EpisodeEnd) and vec.t_end[i] == request.t_end
        assert vec.decisions[i].tolist() == list(request.decisions.values())


@pytest.mark.parametrize("backend", BACKENDS)
def test_snapshot_matches_observations(hm: OrderSet, backend: str) -> None:
    sim = Simulator(hm, backend)
    request = sim.reset(3)
    seen = set()
    while isinstance(request, DecisionRequest):
        snap, obs = sim.snapshot(), sim.observation()
        if request.agent == AgentId.PR1:
            for c, conveyor in enumerate(snap["conveyors"]):
                items = conveyor["items"]
                head = obs[3 + 4 * c]
                assert head == (-20 if not items else (items[0][0] + 21700) / 21700 * 20 - 10)
                assert obs[3 + 4 * c + 1] + obs[3 + 4 * c + 3] == len(items)
            assert (obs[0], obs[1], obs[2]) == (snap["pr1"]["pos"], snap["pr1"]["dir"], snap["n_rot"])
        elif request.agent == AgentId.PR2:
            assert obs[0] == (snap["n_sorted"] - 100) / 20 and obs[1] == snap["pr2"]["pos"] * 2 - 4
            for b, box in enumerate(snap["boxes"]):
                assert obs[3 + 29 * b + 28] == sum(n for _, n in box["unsorted"])
        elif request.agent == AgentId.FR and request.k >= 4:
            assert obs[1] == sum(n for box in snap["boxes"] for _, n in box["unsorted"])
            assert obs[4] * 5 == hm.n_ship - snap["n_alloc"]
        elif request.agent == AgentId.PC:
            conveyor = snap["conveyors"][request.conveyor]
            assert conveyor["loading_type"] == -1 and conveyor["put_countdown"] == 0
            assert obs[1 + 3 * request.conveyor + 2] == len(conveyor["items"])
        seen.add(request.agent)
        request = sim.step(random_action(request.mask, 3, request.agent, request.k))
    assert seen == set(AgentId)


@pytest.mark.parametrize("backend", BACKENDS)
def test_call_order_and_invalid_actions(lm: OrderSet, backend: str) -> None:
    sim = Simulator(lm, backend)
    with pytest.raises(StepOrderError):
        sim.step(0)
    with pytest.raises(StepOrderError):
        sim.actor_input()
    request = sim.reset(1)
    for _ in range(6):
        request = sim.step(int(np.flatnonzero(request.mask)[0]))
    assert request.agent == AgentId.PC and request.conveyor == 2
    before = (sim.snapshot(), sim.actor_input(), sim.global_state(), request.mask.copy())
    masked = int(np.flatnonzero(request.mask == 0)[0])
    for bad in (masked, -1, lm.n_type):
        with pytest.raises(InvalidActionError, match=r"PC at k=6"):
            sim.step(bad)
    after = (sim.snapshot(), sim.actor_input(), sim.global_state(), sim.pending.mask)
    assert before[0] == after[0]
    for x, y in zip(before[1:], after[1:]):
        np.testing.assert_array_equal(x, y)
    end = run_index_policy(sim, 1, highest=False)
    assert end.t_end == 51189
    with pytest.raises(StepOrderError):
        sim.step(0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_seed_same_episode(hm: OrderSet, backend: str) -> None:
    """Lockstep seed test: two simulators with one seed and one action sequence agree on everything."""
    one, two = Simulator(hm, backend), Simulator(hm, backend)
    a, b = one.reset(77), two.reset(77)
    while isinstance(a, DecisionRequest):
        assert (a.k, a.agent, a.frame, a.mask.tolist()) == (b.k, b.agent, b.frame, b.mask.tolist())
        np.testing.assert_array_equal(one.global_state(), two.global_state())
        action = random_action(a.mask, 77, a.agent, a.k)
        a, b = one.step(action), two.step(action)
    assert a == b and a.n_decisions == sum(a.decisions.values())
    assert [AGENT_NAMES[i] for i in range(4)] == list(a.decisions)


def test_safety_cap_raises(lm: OrderSet, monkeypatch: pytest.MonkeyPatch) -> None:
    """§1 / Q26: an episode that has not ended by t_max is an error, not a silently truncated episode."""
    import aope_sim_node.sim.reference as reference

    monkeypatch.setattr(reference, "T_MAX", 500)
    sim = ReferenceSim(*lm.backend_args())
    sim.reset(1)
    with pytest.raises(RuntimeError, match="safety cap of 500 ticks"):
        while not sim.done:
            sim.step(int(np.flatnonzero(sim.mask())[0]))

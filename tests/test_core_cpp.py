"""The compiled core on its own: noise and counter generators, closed-form skipping against tick-by-tick, the
built-in policies against the §19.2 tables and the Python-called path, VecSim against single episodes, errors,
and the stub against the module. (tests/test_simulator.py checks both backends through Simulator.)
"""

from __future__ import annotations

import ast
import random
from pathlib import Path

import numpy as np
import pytest

from aope_sim_node.sim.counter_rng import choose_valid, counter_hash
from aope_agents.rollout.episode import run_episode
from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import OBS_DIMS, RULE_FEATURE_DIMS
from aope_sim_node.sim import _core
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.sim.orders import OrderSet, load_orders
from conftest import INDEX_POLICY_ROWS, RULE_ROWS, TRACE_FILES, random_action, read_trace

STUB = Path(_core.__file__).resolve().parent / "_core.pyi"
if not STUB.exists():  # editable installs keep the stub beside the sources
    STUB = Path(__file__).resolve().parents[1] / "aope_sim_node" / "sim" / "_core.pyi"


def make_sim(orders: OrderSet, skip: bool = True) -> _core.Sim:
    sim = _core.Sim(*orders.backend_args())
    sim.skip_idle_ticks = skip
    return sim


# ------------------------------------------------------------------------------------------ generators


def test_noise_is_cpython_random() -> None:
    """§20: the test vector, and CPython's own draws for one- and multi-word seeds."""
    assert _core.noise_normals(1, 3).tolist() == [0.12149117152874125, -0.002845089102156978, 0.24618144582333215]
    for seed in (0, 2, 12345, 2**32 - 1, 2**32 + 7, 2**62 + 12345, -5):
        expected = random.Random(seed)
        assert _core.noise_normals(seed, 2000).tolist() == [expected.normalvariate(0.0, 0.2) for _ in range(2000)]


def test_counter_generator_matches_python() -> None:
    keys = np.random.default_rng(3).integers(0, 2**62, size=(3000, 4))
    keys[:, 1] %= 4
    keys[:, 2] %= 700
    keys[:, 3] %= 20
    rng = np.random.default_rng(4)
    for seed, agent, k, stream in keys.tolist():
        assert _core.counter_hash(seed, agent, k, stream) == counter_hash(seed, agent, k, stream)
        mask = (rng.random(int(rng.integers(1, 96))) < 0.4).astype(np.int8)
        mask[int(rng.integers(mask.size))] = 1
        assert _core.counter_choose(mask, seed, agent, k, stream) == choose_valid(mask, seed, agent, k, stream)[0]


# ------------------------------------------------------------------------------------------ tick-exactness


def assert_same_request(a: _core.Sim, b: _core.Sim, where: str) -> None:
    assert (a.k, a.agent, a.conveyor, a.frame, a.tick) == (b.k, b.agent, b.conveyor, b.frame, b.tick), where
    assert a.mask().tolist() == b.mask().tolist(), where
    assert a.snapshot() == b.snapshot(), where
    for payload in ("observation", "actor_input", "global_state", "rule_features"):
        np.testing.assert_array_equal(getattr(a, payload)(), getattr(b, payload)(), err_msg=f"{where} {payload}")


@pytest.mark.parametrize("spec", ["LM", "HM", "generated:low-mix:4", "generated:high-mix:5"])
def test_skipping_equals_tick_by_tick(spec: str) -> None:
    """Every request, payload and snapshot of the closed-form skips equals ticking one tick at a time."""
    orders = load_orders(spec)
    skipping, ticking = make_sim(orders, skip=True), make_sim(orders, skip=False)
    for seed in (31, 32):
        skipping.reset(seed)
        ticking.reset(seed)
        while not skipping.done:
            assert_same_request(skipping, ticking, f"{spec} seed {seed} k={skipping.k}")
            action = random_action(skipping.mask(), seed, skipping.agent, skipping.k)
            assert skipping.step(action) == ticking.step(action)
        assert ticking.done and (skipping.t_end, skipping.decision_counts) == (ticking.t_end, ticking.decision_counts)
        assert skipping.snapshot() == ticking.snapshot()


@pytest.mark.parametrize("policy", ["random:3", "first-valid", "last-valid", "F3-P7-R4-S2", "F7-P0-R1-S6"])
def test_skipping_keeps_every_end_tick(policy: str) -> None:
    """Many whole episodes of the fast path: the same T_end and decision counts with and without skipping."""
    for spec in ("LM", "HM", "generated:high-mix:8"):
        args, seeds = load_orders(spec).backend_args(), np.arange(200, 216)
        skipping = _core.run_episodes(*args, seeds, policy)
        ticking = _core.run_episodes(*args, seeds, policy, skip_idle_ticks=False)
        assert skipping[0].tolist() == ticking[0].tolist() and skipping[1].tolist() == ticking[1].tolist(), spec


@pytest.mark.parametrize("trace", TRACE_FILES, ids=[p.name.split(".")[0] for p in TRACE_FILES])
def test_public_trace_tick_by_tick(trace: Path) -> None:
    """The traces with skipping off (test_simulator.py replays them with the default, skipping on)."""
    header, decisions, end = read_trace(trace)
    sim = make_sim(load_orders(header["dataset"]), skip=False)
    sim.reset(header["seed"])
    for line in decisions:
        where = f"k={line['k']}"
        assert (sim.k, sim.frame, sim.mask().tolist()) == (line["k"], line["frame"], line["mask"]), where
        np.testing.assert_allclose(sim.actor_input(), line["actor_input"], rtol=0, atol=1e-9, err_msg=where)
        np.testing.assert_allclose(sim.global_state(), line["global_state"], rtol=0, atol=1e-9, err_msg=where)
        sim.step(line["action"])
    assert sim.done and sim.t_end == end["t_end"]
    assert dict(zip(end["decisions"], sim.decision_counts)) == end["decisions"]


def test_events_switch_skipping_off_without_changing_the_episode(lm: OrderSet) -> None:
    recorded, plain = make_sim(lm), make_sim(lm)
    recorded.set_event_recording(True)
    for sim in (recorded, plain):
        sim.reset(9)
        while not sim.done:
            sim.step(random_action(sim.mask(), 9, sim.agent, sim.k))
    assert (recorded.t_end, recorded.decision_counts) == (plain.t_end, plain.decision_counts)
    events = recorded.drain_events()
    assert len({(e[1], e[2]) for e in events if e[0] == 4}) == 9  # the first tick reports every unit
    last = {(process, index): status for _, process, index, status, _ in events}
    assert [last[("FR", slot)] for slot in range(4)] == ["idle"] * 4 and events[-1][0] <= recorded.t_end
    assert recorded.drain_events() == [] and plain.drain_events() == []


# ------------------------------------------------------------------------------------------ built-in policies

@pytest.mark.parametrize("row", INDEX_POLICY_ROWS, ids=[f"{r['orders']}-{r['policy']}" for r in INDEX_POLICY_ROWS])
def test_builtin_index_policies_end_ticks(row: dict) -> None:
    t_end, decisions = _core.run_episodes(*load_orders(row["orders"]).backend_args(), np.array(row["seeds"]),
                                          row["policy"])
    assert t_end.tolist() == row["t_end"]
    assert decisions.tolist() == row["decisions"]


@pytest.mark.parametrize(("dataset", "policy", "seed", "t_end"), RULE_ROWS, ids=[f"{r[0]}-{r[1]}" for r in RULE_ROWS])
def test_builtin_rules_end_ticks(dataset: str, policy: str, seed: int, t_end: int) -> None:
    ticks, _ = _core.run_episodes(*load_orders(dataset).backend_args(), np.array([seed]), policy)
    assert ticks.tolist() == [t_end]


@pytest.mark.parametrize("spec", ["random:5", "random", "F3-P7-R4-S2", "F1-P6-R5-S2",
                                  "fr=F4,pc=random:2,pr1=last-valid,pr2=S0"])
def test_builtin_policies_equal_the_python_called_path(hm: OrderSet, spec: str) -> None:
    """The fast path takes the same actions as the aope_agents policies asked from Python at every decision."""
    policy = resolve(spec)
    assert policy.builtin_ids is not None
    seeds = [3, 4]
    t_end, decisions = _core.run_episodes(*hm.backend_args(), np.array(seeds), list(policy.builtin_ids))
    sim = Simulator(hm, "cpp")
    for seed, ticks, counts in zip(seeds, t_end.tolist(), decisions.tolist()):
        end = run_episode(sim, policy, seed)
        assert (end.t_end, list(end.decisions.values())) == (ticks, counts), f"seed {seed}"


def test_threads_give_the_same_results(lm: OrderSet) -> None:
    seeds = np.arange(40, 56)
    one = _core.run_episodes(*lm.backend_args(), seeds, "random:1", 1)
    two = _core.run_episodes(*lm.backend_args(), seeds, "random:1", 2)
    assert one[0].tolist() == two[0].tolist() and one[1].tolist() == two[1].tolist()


# ------------------------------------------------------------------------------------------ VecSim


def test_vecsim_equals_single_episodes(lm: OrderSet) -> None:
    seeds = np.array([5, 6, 7, 8])
    vec = _core.VecSim(*lm.backend_args(), len(seeds))
    arrays = {name: getattr(vec, name) for name in ("agent", "k", "masks", "actor_inputs", "global_states")}
    assert vec.all_done and (vec.agent == -1).all()
    vec.reset(seeds)
    singles = [make_sim(lm) for _ in seeds]
    for sim, seed in zip(singles, seeds):
        sim.reset(int(seed))
    steps = 0
    while not vec.all_done:
        inputs, states, features = vec.fill_actor_inputs(), vec.fill_global_states(), vec.fill_rule_features()
        actions = np.zeros(len(seeds), np.int64)
        for i, sim in enumerate(singles):
            if sim.done:
                assert vec.done[i] and vec.agent[i] == vec.k[i] == -1 and vec.t_end[i] == sim.t_end
                assert not vec.masks[i].any() and not inputs[i].any() and not states[i].any()
                continue
            request = (sim.agent, sim.k, sim.frame, sim.conveyor)
            assert (vec.agent[i], vec.k[i], vec.frame[i], vec.conveyor[i]) == request
            mask = sim.mask()
            assert vec.masks[i, : mask.size].tolist() == mask.tolist() and not vec.masks[i, mask.size :].any()
            x = sim.actor_input()
            np.testing.assert_array_equal(inputs[i, : x.size], x)
            assert not inputs[i, x.size :].any()
            np.testing.assert_array_equal(states[i], sim.global_state())
            table = sim.rule_features()
            np.testing.assert_array_equal(features[i, : table.shape[0], : table.shape[1]], table)
            assert vec.decisions[i].tolist() == list(sim.decision_counts)
            actions[i] = random_action(mask, int(seeds[i]), sim.agent, sim.k)
            sim.step(int(actions[i]))
        vec.step(actions)
        steps += 1
    assert all(getattr(vec, name) is array for name, array in arrays.items())  # filled in place
    assert vec.t_end.tolist() == [sim.t_end for sim in singles]
    assert [row.tolist() for row in vec.decisions] == [list(sim.decision_counts) for sim in singles]
    assert steps == max(sum(sim.decision_counts) for sim in singles)
    with pytest.raises(RuntimeError, match="every episode has ended"):
        vec.step(np.zeros(len(seeds), np.int64))


def test_vecsim_invalid_action_steps_nothing(hm: OrderSet) -> None:
    vec = _core.VecSim(*hm.backend_args(), 3)
    vec.reset(np.array([1, 2, 3]))
    vec.step(np.array([0, 1, 2]))  # reset decisions: every shipment is still free
    before = (vec.k.copy(), vec.masks.copy(), vec.snapshot(1))
    actions = np.array([2, 1, 0])  # shipment 1 is taken in episode 1
    with pytest.raises(ValueError, match=r"episode 1 \(seed 2\): invalid action 1 for FR at k=1, tick 0"):
        vec.step(actions)
    assert vec.k.tolist() == before[0].tolist() and (vec.masks == before[1]).all() and vec.snapshot(1) == before[2]
    with pytest.raises(ValueError, match="length 3"):
        vec.step(np.array([0, 0]))
    with pytest.raises(IndexError, match="outside 0..2"):
        vec.snapshot(3)


# ------------------------------------------------------------------------------------------ errors and stub


@pytest.mark.parametrize(
    ("ship_types", "ship_counts", "locations", "message"),
    [
        ([[0, 1]], [[1, 1]], [0, 6], r"type_locations\[1\] = 6, expected a storage location 0..5"),
        ([[0, 2]], [[1, 1]], [0, 1], r"ship_types\[0\]\[1\] = 2, expected a type index 0..1"),
        ([[0, 1]], [[1, 0]], [0, 1], r"ship_counts\[0\]\[1\] = 0, expected a positive count"),
        ([[1, 1]], [[1, 1]], [0, 1], r"ship_types\[0\]\[1\] = 1 appears twice in shipment 0"),
        ([[0], [1]], [[1]], [0, 1], "ship_counts has 1 shipments, ship_types has 2"),
    ],
)
def test_bad_order_data_is_refused(ship_types: list, ship_counts: list, locations: list, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _core.Sim(ship_types, ship_counts, locations)


def test_call_order_and_bad_specs(lm: OrderSet) -> None:
    sim = make_sim(lm)
    for call in (lambda: sim.step(0), sim.mask, sim.observation, sim.global_state, sim.rule_features, sim.snapshot):
        with pytest.raises(RuntimeError, match="before reset"):
            call()
    sim.reset(1)
    with pytest.raises(ValueError, match=r"invalid action 42 for FR at k=0, tick 0 \(frame 0\): out of range 0..41"):
        sim.step(42)
    assert sim.k == 0 and sim.mask().all()
    assert [sim.actor_dim(a) for a in range(4)] == [o + sim.n_actions(a) + 1 for a, o in enumerate(OBS_DIMS)]
    assert sim.observation().size == OBS_DIMS[0] and sim.rule_features().shape == (42, RULE_FEATURE_DIMS[0])
    for spec, message in [("F9-P0-R0-S0", "rule index outside 0..7"), ("P3", "unknown policy"),
                          ("random:x", "not a non-negative integer")]:
        with pytest.raises(ValueError, match=message):
            _core.run_episodes(*lm.backend_args(), np.array([1]), spec)


def test_stub_matches_the_module() -> None:
    def declared(body: list[ast.stmt]) -> set[str]:
        """The functions and annotated names (constants, class attributes) a stub body declares."""
        return ({node.name for node in body if isinstance(node, ast.FunctionDef)}
                | {node.target.id for node in body if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)})

    tree = ast.parse(STUB.read_text(encoding="utf-8"))
    stub: dict[str, set[str]] = {name: set() for name in declared(tree.body)}
    stub |= {node.name: declared(node.body) for node in tree.body if isinstance(node, ast.ClassDef)}
    exported = {name for name in dir(_core) if not name.startswith("__")} | {"__version__"}
    assert set(stub) == exported
    for name, members in stub.items():
        if members:
            public = {m for m in dir(getattr(_core, name)) if not m.startswith("_")} | {"__init__", "__len__"} & members
            assert members == public, name

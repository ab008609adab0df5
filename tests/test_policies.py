"""Policies and the registry: rule choices on hand-built feature tables, random draws, replay, spec parsing."""

from __future__ import annotations

import gzip
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aope_agents.policies.basic import FirstValidPolicy, LastValidPolicy, RandomPolicy
from aope_sim_node.sim.counter_rng import choose_valid, counter_hash, counter_hash_batch
from aope_agents.rollout.episode import run_episode, run_vec_episodes
from aope_agents.policies.errors import NoValidActionError, PolicySpecError, ReplayMismatchError
from aope_sim_node.sim.traces import TraceFormatError
from aope_agents.policies.policy import Policy, PolicyBatch, PolicyRequest
from aope_agents.policies.registry import resolve, resolve_agent
from aope_agents.policies.rules import RulePolicy
from aope_sim_node.sim.traces import TraceWriter, read_trace
from aope_interfaces_py.agents import RULE_FEATURE_DIMS, AgentId
from aope_sim_node.sim.simulator import Simulator, VecSimulator
from aope_sim_node.sim.orders import load_orders
from tests.conftest import RULE_ROWS

SHARED_VECTORS = Path(__file__).resolve().parents[1].parent / "shared" / "vectors"
REPO_ROOT = Path(__file__).resolve().parents[1]


def request(agent: AgentId, mask: list[int], features: np.ndarray | None = None, seed: int = 1, k: int = 0,
            frame: int = 0) -> PolicyRequest:
    return PolicyRequest(seed=seed, k=k, agent=agent, conveyor=-1, frame=frame, mask=np.array(mask, dtype=np.int8),
                         rule_features=features)


# count/distance table shared by PC, PR1 and PR2: rows 0 and 6 are masked out and would win several rules otherwise
COUNT_DISTANCE_TABLE = np.array([[99, 0], [3, 20], [3, 40], [1, 40], [1, 30], [3, 20], [0, 999], [2, 20]], float)
COUNT_DISTANCE_MASK = [0, 1, 1, 1, 1, 1, 0, 1]
# rule: 0 most+closest, 1 most+farthest, 2 fewest+closest, 3 fewest+farthest, 4 closest+most, 5 closest+fewest,
#       6 farthest+most, 7 farthest+fewest; rule 0 and 4 end in a tie (rows 1 and 5) that the lowest index breaks
COUNT_DISTANCE_CHOICE = [1, 2, 4, 3, 1, 7, 2, 3]

# FR columns [items, types, shared, new]; row 0 masked out
FR_TABLE = np.array([[100, 100, 100, 0], [5, 3, 2, 1], [8, 4, 1, 3], [2, 2, 0, 2], [8, 5, 3, 2], [2, 1, 1, 0]], float)
FR_MASK = [0, 1, 1, 1, 1, 1]
# F0 most items (tie 2/4), F1 fewest items (tie 3/5), F2 most types, F3 fewest types, F4 most shared, F5 most new,
# F6 shared−new (tie 1/4/5), F7 new−shared (tie 2/3)
FR_CHOICE = [2, 3, 4, 5, 4, 2, 1, 2]


@pytest.mark.parametrize("rule", range(8))
def test_fr_rule_choice(rule: int) -> None:
    policy = RulePolicy(AgentId.FR, rule)
    assert policy.act(request(AgentId.FR, FR_MASK, FR_TABLE)) == (FR_CHOICE[rule], 0.0)


@pytest.mark.parametrize("agent", [AgentId.PC, AgentId.PR1, AgentId.PR2])
@pytest.mark.parametrize("rule", range(8))
def test_count_distance_rule_choice(agent: AgentId, rule: int) -> None:
    policy = RulePolicy(agent, rule)
    assert policy.act(request(agent, COUNT_DISTANCE_MASK, COUNT_DISTANCE_TABLE)) == (COUNT_DISTANCE_CHOICE[rule], 0.0)


def test_pr1_head_item_reading() -> None:
    # conveyor 0: head at the pick point, run 1; conveyor 1: head 30 px away, run 3; conveyor 2 empty
    features = np.array([[1, 0], [3, 30], [0, 0]], float)
    mask = [1, 1, 0]
    assert RulePolicy(AgentId.PR1, 4).act(request(AgentId.PR1, mask, features))[0] == 0
    assert RulePolicy(AgentId.PR1, 0).act(request(AgentId.PR1, mask, features))[0] == 1
    assert RulePolicy(AgentId.PR1, 6).act(request(AgentId.PR1, mask, features))[0] == 1
    assert RulePolicy(AgentId.PR1, 2).act(request(AgentId.PR1, mask, features))[0] == 0


def test_rule_single_valid_action_and_errors() -> None:
    policy = RulePolicy(AgentId.PR2, 1)
    assert policy.act(request(AgentId.PR2, [0, 0, 1, 0], np.zeros((4, 2))))[0] == 2
    with pytest.raises(NoValidActionError, match="k=7"):
        policy.act(request(AgentId.PR2, [0, 0, 0, 0], np.zeros((4, 2)), k=7))
    with pytest.raises(ValueError, match=r"shape \(1, 4, 2\), got \(1, 3, 2\)"):
        policy.act(request(AgentId.PR2, [1, 1, 1, 1], np.zeros((3, 2))))
    with pytest.raises(ValueError, match="got None"):
        policy.act(request(AgentId.PR2, [1, 1, 1, 1]))
    with pytest.raises(ValueError, match="S1 is for PR2, asked for PC"):
        policy.act(request(AgentId.PC, [1, 1, 1, 1], np.zeros((4, 2))))


def random_batch(agent: AgentId, n_rows: int, n_actions: int, rng: np.random.Generator) -> PolicyBatch:
    masks = (rng.random((n_rows, n_actions)) < 0.5).astype(np.int8)
    masks[np.arange(n_rows), rng.integers(0, n_actions, n_rows)] = 1
    features = rng.integers(0, 4, (n_rows, n_actions, RULE_FEATURE_DIMS[agent])).astype(float)
    return PolicyBatch(agent=agent, seeds=rng.integers(0, 2**40, n_rows), ks=rng.integers(0, 700, n_rows),
                       masks=masks, rule_features=features)


def rows(batch: PolicyBatch) -> list[PolicyRequest]:
    features = batch.rule_features
    return [PolicyRequest(seed=int(batch.seeds[i]), k=int(batch.ks[i]), agent=batch.agent, conveyor=-1, frame=0,
                          mask=batch.masks[i], rule_features=None if features is None else features[i])
            for i in range(len(batch.ks))]


@pytest.mark.parametrize("agent", list(AgentId))
def test_act_batch_equals_act_row_by_row(agent: AgentId) -> None:
    rng = np.random.default_rng(int(agent))
    batch = random_batch(agent, 300, 9, rng)
    policies: list[Policy] = [RandomPolicy(0), RandomPolicy(5), FirstValidPolicy(), LastValidPolicy()]
    policies += [RulePolicy(agent, rule) for rule in range(8)]
    for policy in policies:
        actions, log_probs = policy.act_batch(batch)
        one_by_one = [policy.act(row) for row in rows(batch)]
        assert actions.tolist() == [a for a, _ in one_by_one], policy.policy_id
        assert log_probs.tolist() == [lp for _, lp in one_by_one], policy.policy_id
        assert all(batch.masks[i, a] == 1 for i, a in enumerate(actions)), policy.policy_id


def test_first_and_last_valid() -> None:
    assert FirstValidPolicy().act(request(AgentId.PC, [0, 0, 1, 1, 0])) == (2, 0.0)
    assert LastValidPolicy().act(request(AgentId.PC, [0, 0, 1, 1, 0])) == (3, 0.0)
    with pytest.raises(NoValidActionError, match="k=3"):
        FirstValidPolicy().act(request(AgentId.PC, [0, 0, 0], k=3))


def test_random_is_uniform_over_valid_actions() -> None:
    mask = np.array([0, 1, 1, 0, 1, 1, 1, 0], dtype=np.int8)
    n_draws = 40_000
    masks = np.tile(mask, (n_draws, 1))
    actions, log_probs = RandomPolicy(0).act_batch(PolicyBatch(AgentId.PC, np.arange(n_draws) // 700,
                                                              np.arange(n_draws) % 700, masks))
    counts = np.bincount(actions, minlength=mask.size)
    assert counts[mask == 0].sum() == 0
    expected = n_draws / 5
    sigma = math.sqrt(n_draws * 0.2 * 0.8)
    assert np.all(np.abs(counts[mask == 1] - expected) < 5 * sigma), counts
    # chi-square with 4 degrees of freedom: 0.1 % quantile is 18.47
    assert ((counts[mask == 1] - expected) ** 2 / expected).sum() < 18.47
    assert np.all(log_probs == -math.log(5))


def test_random_depends_only_on_its_key() -> None:
    rng = np.random.default_rng(3)
    batch = random_batch(AgentId.PR2, 500, 4, rng)
    order = rng.permutation(500)
    shuffled = PolicyBatch(batch.agent, batch.seeds[order], batch.ks[order], batch.masks[order])
    actions, _ = RandomPolicy(2).act_batch(batch)
    actions_shuffled, _ = RandomPolicy(2).act_batch(shuffled)
    assert actions[order].tolist() == actions_shuffled.tolist()
    # a second policy object, and the generator itself, agree
    first = rows(batch)[0]
    assert RandomPolicy(2).act(first)[0] == choose_valid(first.mask, first.seed, int(first.agent), first.k, 2)[0]
    # different streams and different agents draw differently
    other_stream, _ = RandomPolicy(3).act_batch(batch)
    assert (other_stream != actions).mean() > 0.3
    other_agent, _ = RandomPolicy(2).act_batch(PolicyBatch(AgentId.PC, batch.seeds, batch.ks, batch.masks))
    assert (other_agent != actions).mean() > 0.3


def test_batched_hash_equals_the_scalar_hash() -> None:
    seeds = np.array([0, 1, 2**31, 2**32 - 1, 10001, 77], dtype=np.int64)
    ks = np.array([0, 5, 700, 2**40, 3, 1], dtype=np.int64)
    for agent in AgentId:
        for stream in (0, 1, 902):
            scalar = [counter_hash(int(seed), int(agent), int(k), stream) for seed, k in zip(seeds, ks, strict=True)]
            assert counter_hash_batch(seeds, int(agent), ks, stream).tolist() == scalar


def test_random_memo_of_the_agent_key_changes_nothing() -> None:
    policy = RandomPolicy(1)
    mask = np.array([1, 0, 1, 1, 1, 0, 1], dtype=np.int8)
    keys = [(seed, agent, k) for k in range(40) for seed in (1, 2) for agent in (AgentId.PC, AgentId.PR2, AgentId.PC)]
    for seed, agent, k in keys:
        action, log_prob = policy.act(PolicyRequest(seed=seed, k=k, agent=agent, conveyor=-1, frame=0, mask=mask))
        assert action == choose_valid(mask, seed, int(agent), k, 1)[0]
        assert log_prob == -math.log(5)


def test_random_is_the_same_in_another_process() -> None:
    code = ("import numpy as np; from aope_agents.policies.basic import RandomPolicy;"
            "from aope_agents.policies.policy import PolicyBatch;"
            "from aope_interfaces_py.agents import AgentId;"
            "print(RandomPolicy(7).act_batch(PolicyBatch(AgentId.FR, np.arange(50), np.arange(50) * 3,"
            " np.ones((50, 42), np.int8)))[0].tolist())")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    here = [RandomPolicy(7).act(PolicyRequest(seed=s, k=3 * s, agent=AgentId.FR, conveyor=-1, frame=0,
                                              mask=np.ones(42, np.int8)))[0] for s in range(50)]
    assert json.loads(out.stdout) == here


def write_small_trace(path: Path) -> None:
    with TraceWriter(path, dataset="LM", seed=5, policy="first-valid") as writer:
        writer.decision(AgentId.FR, 0, 1, np.array([1, 1, 0]), np.zeros(3), np.zeros(2))
        writer.decision(AgentId.PC, 4, 0, np.array([1, 0]), np.zeros(3), np.zeros(2))
        writer.end(t_end=10, makespan_s=1.0, decisions={"FR": 1, "PC": 1, "PR1": 0, "PR2": 0})


def test_replay_returns_the_trace_actions_and_names_mismatches(tmp_path: Path) -> None:
    path = tmp_path / "small.jsonl.gz"
    write_small_trace(path)
    policy = resolve(f"replay:{path}")
    assert policy.name == f"replay:{path}"
    replay = policy[AgentId.FR]
    assert replay is policy[AgentId.PR2]
    assert replay.act(request(AgentId.FR, [1, 1, 0], frame=0, k=0)) == (1, 0.0)
    assert replay.act(request(AgentId.PC, [1, 0], frame=4, k=1)) == (0, 0.0)
    with pytest.raises(ReplayMismatchError, match="k=1: agent PR1 asks, the trace has PC"):
        replay.act(request(AgentId.PR1, [1, 0], frame=4, k=1))
    with pytest.raises(ReplayMismatchError, match="k=1: frame 5, the trace has 4"):
        replay.act(request(AgentId.PC, [1, 0], frame=5, k=1))
    with pytest.raises(ReplayMismatchError, match=r"k=0: mask \[1, 1, 1\], the trace has \[1, 1, 0\]"):
        replay.act(request(AgentId.FR, [1, 1, 1], frame=0, k=0))
    with pytest.raises(ReplayMismatchError, match="k=2: the trace has only 2 decisions"):
        replay.act(request(AgentId.FR, [1, 1, 0], frame=9, k=2))


def test_every_kind_checks_its_fit_through_the_policy_protocol(tmp_path: Path) -> None:
    """The agent node asks every policy, whatever its kind, whether it fits before taking it: only a replay of
    other orders or other action counts refuses (learned kinds are checked when resolved for the orders)."""
    path = tmp_path / "small.jsonl.gz"
    write_small_trace(path)
    lm = load_orders("LM")
    for spec in ("random", "first-valid", "last-valid", "F3", f"replay:{path}", "cdsc"):
        policy = resolve_agent(spec, AgentId.FR, lm)
        assert isinstance(policy, Policy)
        policy.check_fits(AgentId.FR, 3, "LM")
    replay = resolve_agent(f"replay:{path}", AgentId.FR)
    with pytest.raises(ReplayMismatchError, match="recorded on orders 'LM', this agent runs 'HM'"):
        replay.check_fits(AgentId.FR, 3, "HM")
    with pytest.raises(ReplayMismatchError, match="k=0: FR has 3 actions in the trace, 42 here"):
        replay.check_fits(AgentId.FR, 42, "LM")


def test_read_shared_trace() -> None:
    trace = read_trace(SHARED_VECTORS / "LM_seed1_first-valid.jsonl.gz")
    assert trace.header == {"kind": "header", "dataset": "LM", "seed": 1, "policy": "first-valid", "format": 1}
    assert trace.end["t_end"] == 51189
    assert len(trace.decisions) == sum(trace.end["decisions"].values()) == 613
    replay = resolve_agent(f"replay:{trace.path}", AgentId.FR)
    first = trace.decisions[0]
    assert replay.act(request(AgentId.FR, first.mask.tolist(), frame=0, k=0)) == (first.action, 0.0)


@pytest.mark.parametrize(("lines", "message"), [
    (['{"kind": "decision"}'], "line 1: the first line must be the header"),
    (['{"kind": "header", "format": 1}', "not json"], "line 2: not JSON"),
    (['{"kind": "header", "format": 1}', '{"kind": "decision", "k": 1}'], "line 2: decision k must be 0"),
    (['{"kind": "header", "format": 1}', '{"kind": "decision", "k": 0, "agent": "XX"}'], "line 2: agent must be"),
    (['{"kind": "header", "format": 1}', '{"kind": "decision", "k": 0, "agent": "FR"}'], "missing field 'frame'"),
    (['{"kind": "header", "format": 1}'], "incomplete trace: no end line"),
    (['{"kind": "header", "format": 2}', '{"kind": "end"}'], "format must be 1, got 2"),
    (['{"kind": "header", "format": 1}', '{"kind": "end"}', '{"kind": "end"}'], "line 3: a 'end' line after"),
])
def test_trace_format_errors(tmp_path: Path, lines: list[str], message: str) -> None:
    path = tmp_path / "bad.jsonl.gz"
    with gzip.open(path, "wt") as stream:
        stream.write("\n".join(lines) + "\n")
    with pytest.raises(TraceFormatError, match=message):
        read_trace(path)


def test_trace_writer_leaves_nothing_when_unfinished(tmp_path: Path) -> None:
    path = tmp_path / "t.jsonl.gz"
    with pytest.raises(RuntimeError), TraceWriter(path, dataset="LM", seed=1, policy="x"):
        raise RuntimeError("episode failed")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("spec", "name", "ids"), [
    ("random", "random:0", ["random:0"] * 4),
    ("random:3", "random:3", ["random:3"] * 4),
    ("first-valid", "first-valid", ["first-valid"] * 4),
    ("last-valid", "last-valid", ["last-valid"] * 4),
    ("F3-P7-R4-S2", "F3-P7-R4-S2", ["F3", "P7", "R4", "S2"]),
    ("fr=F3,pc=random,pr1=R4,pr2=S2", "fr=F3,pc=random:0,pr1=R4,pr2=S2", ["F3", "random:0", "R4", "S2"]),
    (" PR2 = S1 , default = first-valid ", "fr=first-valid,pc=first-valid,pr1=first-valid,pr2=S1",
     ["first-valid"] * 3 + ["S1"]),
    ("fr=F0,pc=P0,pr1=R0,pr2=S0", "F0-P0-R0-S0", ["F0", "P0", "R0", "S0"]),
])
def test_registry_resolves(spec: str, name: str, ids: list[str]) -> None:
    joint = resolve(spec)
    assert joint.name == name
    assert [joint[agent].policy_id for agent in AgentId] == ids
    assert all(isinstance(joint[agent], Policy) for agent in AgentId)
    assert [resolve_agent(spec, agent).policy_id for agent in AgentId] == ids
    assert resolve(joint.name).name == name  # a joint policy's name is a spec of itself


def test_registry_builtin_ids(tmp_path: Path) -> None:
    assert resolve("F3-P7-R4-S2").builtin_ids == ("F3", "P7", "R4", "S2")
    assert resolve("fr=F3,pc=random,pr1=last-valid,pr2=S2").builtin_ids == ("F3", "random:0", "last-valid", "S2")
    write_small_trace(tmp_path / "t.jsonl.gz")
    assert resolve(f"fr=F3,pc=replay:{tmp_path / 't.jsonl.gz'},default=random").builtin_ids is None


@pytest.mark.parametrize(("spec", "message"), [
    ("", "empty policy spec"),
    ("bogus", "unknown policy 'bogus'"),
    ("F9", "rule 'F9': the index must be 0..7, got 9"),
    ("F3-P7-R4", "unknown policy 'F3-P7-R4'"),
    ("F3-P7-R9-S2", "rule 'R9'"),
    ("P3", "rule 'P3' is a rule of PC, not of FR"),
    ("fr=P3,default=random", "rule 'P3' is a rule of PC, not of FR"),
    ("fr=F3,pc=P1", "no policy for pr1, pr2"),
    ("fr=F3,robot=P1,default=random", "unknown role 'robot'"),
    ("fr=F3,fr=F2,default=random", "role 'fr' is given twice"),
    ("fr=F3,pc", "part 'pc' must be ROLE=POLICY"),
    ("random:x", "non-negative integer stream N, got 'x'"),
    ("first-valid:3", "takes no argument"),
    ("replay:", "replay needs a trace file"),
])
def test_registry_errors(spec: str, message: str) -> None:
    with pytest.raises(PolicySpecError, match=message):
        resolve(spec)


def test_registry_missing_replay_file(tmp_path: Path) -> None:
    with pytest.raises(TraceFormatError, match="cannot read the trace"):
        resolve(f"replay:{tmp_path / 'missing.jsonl.gz'}")


def test_resolve_agent_checks_the_role() -> None:
    assert resolve_agent("F3", AgentId.FR).policy_id == "F3"
    assert resolve_agent("F3-P7-R4-S2", AgentId.PR1).policy_id == "R4"
    with pytest.raises(PolicySpecError, match="for PC: rule 'F3' is a rule of FR"):
        resolve_agent("F3", AgentId.PC)


@pytest.mark.parametrize("spec", ["random:2", "last-valid", "F1-P6-R5-S2", "fr=F4,pc=last-valid,pr1=random,pr2=S3"])
def test_batched_driver_equals_single_episodes(spec: str) -> None:
    """One act_batch per agent and step over 5 episodes in lockstep gives each episode's single-run result
    (masks and feature tables are zero-padded in the vectorised form: the driver must cut them to size)."""
    orders = load_orders("HM")
    policy = resolve(spec)
    seeds = [4, 5, 6, 7, 10001]
    batched = run_vec_episodes(VecSimulator(orders, len(seeds)), policy, seeds)
    sim = Simulator(orders)
    assert batched == [run_episode(sim, policy, seed) for seed in seeds]


@pytest.mark.parametrize(("dataset", "spec", "seed", "t_end"), RULE_ROWS, ids=[f"{r[0]}-{r[1]}" for r in RULE_ROWS])
def test_rules_reproduce_the_spec_rule_vectors(dataset: str, spec: str, seed: int, t_end: int) -> None:
    """AOPE_SPEC.md §19.2: rule runs of the §17 reading (PR1 head item) checked against the original simulator."""
    assert run_episode(Simulator(load_orders(dataset)), resolve(spec), seed).t_end == t_end

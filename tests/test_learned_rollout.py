"""A `ckpt:` policy through the real commands: evaluate.sh gives the same episodes in 1 or 2 worker processes, the
collector the same bag content for 1 or 2 workers and lockstep 1 or 16 (and the same as the one-decision-at-a-time
driver), trace.sh writes it, and the resolved ids and their provenance reach the JSON and the bag."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from learned_support import make_checkpoint

from aope_agents.deploy.launch import main as launch_main
from aope_agents.policies.registry import resolve
from aope_agents.rollout.episode import run_episode
from aope_interfaces_py.agents import AGENT_NAMES
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.replay_data import REPLAY_METADATA
from aope_sim_node.recording.bag_reader import read_bag
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.sim.traces import read_trace
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.collector import main as collect_main
from aope_trainer.data.dataset import read_dataset
from aope_trainer.evaluation.evaluate import main as evaluate_main
from aope_trainer.evaluation.trace import main as trace_main

SEEDS = [21, 22, 23]


@pytest.fixture(scope="module")
def lm() -> OrderSet:
    return load_orders("LM")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory, lm: OrderSet) -> Path:
    path = tmp_path_factory.mktemp("learned") / "ckpt"
    make_checkpoint(path, lm, seed=9, output_gain=1.0)
    return path


def test_evaluate_is_the_same_in_one_or_two_processes(tmp_path: Path, checkpoint: Path, lm: OrderSet) -> None:
    results = []
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}.json"
        assert evaluate_main(["--orders", "LM", "--policy", f"ckpt:{checkpoint}", "--episodes", "3", "--seed", "21",
                              "--jobs", str(jobs), "--no-progress", "--json", str(out)]) == 0
        results.append(json.loads(out.read_text()))
    assert results[0]["episodes"] == results[1]["episodes"]
    joint = resolve(f"ckpt:{checkpoint}", lm)
    assert [e["t_end"] for e in results[0]["episodes"]] == [run_episode(Simulator(lm), joint, s).t_end for s in SEEDS]
    assert results[0]["policy"] == joint.name
    assert results[0]["policies"]["PR1"] == {"policy_id": joint[2].policy_id, "spec": f"ckpt:{checkpoint}",
                                             "path": str(checkpoint)}


def test_commands_refuse_a_checkpoint_of_other_orders_before_running(tmp_path: Path, checkpoint: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluate_main(["--orders", "HM", "--policy", f"ckpt:{checkpoint}", "--episodes", "1", "--no-progress"]) == 2
    assert "was trained on LM" in capsys.readouterr().err
    assert collect_main(["--orders", "HM", "--policy", f"ckpt:{checkpoint}", "--out", str(tmp_path / "bag")]) == 2
    assert "was trained on LM" in capsys.readouterr().err and not (tmp_path / "bag").exists()
    # the launcher refuses before it starts a process or makes its run directory
    assert launch_main(["--orders", "HM", "--policy", f"ckpt:{checkpoint}", "--run-dir", str(tmp_path / "run")]) == 2
    assert "was trained on LM" in capsys.readouterr().err and not (tmp_path / "run").exists()


def _bag_answers(path: Path) -> dict[int, tuple[list[int], list[float], list[str]]]:
    return {record.seed: (record.applied.action.tolist(), record.applied.log_prob.tolist(),
                          list(record.applied.policy)) for record in read_episodes(path).episodes}


def test_collect_is_the_same_for_any_workers_and_lockstep(tmp_path: Path, checkpoint: Path, lm: OrderSet) -> None:
    joint = resolve(f"ckpt:{checkpoint}", lm)
    expected: dict[int, tuple[list[int], list[float]]] = {}
    for seed in SEEDS:
        actions: list[int] = []
        log_probs: list[float] = []
        run_episode(Simulator(lm), joint, seed, lambda r, a, p: (actions.append(a), log_probs.append(p)))
        expected[seed] = (actions, log_probs)
    bags = {}
    for workers, lockstep in ((1, 16), (2, 16), (1, 1)):
        out = tmp_path / f"w{workers}_l{lockstep}"
        with Collector(CollectorConfig(orders="LM", workers=workers, lockstep=lockstep)) as collector:
            collector.collect(joint, SEEDS, out)
        bags[(workers, lockstep)] = _bag_answers(out)
    for answers in bags.values():
        assert {seed: (a, p) for seed, (a, p, _) in answers.items()} == expected
    ids = {policy_id for _, _, policies in bags[(1, 16)].values() for policy_id in policies}
    assert ids == {joint[agent].policy_id for agent in range(4)}
    dataset = read_dataset(tmp_path / "w1_l16")
    assert set(dataset.agent(1).policy) == {joint[1].policy_id}
    [file] = read_bag(tmp_path / "w1_l16")
    assert json.loads(file.metadata[REPLAY_METADATA]["policy_provenance"]) == joint.provenance


def test_trace_sh_writes_a_learned_episode(tmp_path: Path, checkpoint: Path, lm: OrderSet) -> None:
    out = tmp_path / "t.jsonl.gz"
    assert trace_main(["--orders", "LM", "--seed", "21", "--policy", f"ckpt:{checkpoint}:greedy", "--out",
                       str(out)]) == 0
    trace = read_trace(out)
    joint = resolve(f"ckpt:{checkpoint}:greedy", lm)
    actions: list[int] = []
    end = run_episode(Simulator(lm), joint, 21, lambda r, a, p: actions.append(a))
    assert [d.action for d in trace.decisions] == actions and trace.end["t_end"] == end.t_end
    assert trace.header["policy"] == joint.name and all(name.lower() + "=" in joint.name for name in AGENT_NAMES)
    np.testing.assert_array_equal(trace.decisions[0].mask, Simulator(lm).reset(21).mask)

"""ONNX policies (issue 21): export_policy.sh --format onnx writes DIR/<AGENT>.onnx, and onnx:DIR runs them through
ONNX Runtime with the compiled core's probabilities, cdsc:greedy's episodes and cdsc's makespan distribution."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
from scipy import stats

from aope_agents.learned.checkpoint import read_checkpoint
from aope_agents.learned.mlp import MaskedActor
from aope_agents.learned.policy import bundled_checkpoint
from aope_agents.policies.errors import PolicyError
from aope_agents.policies.registry import resolve
from aope_agents.rollout.episode import run_episode
from aope_agents.rollout.headless import EpisodeRunner
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import read_dataset

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"


def _export(spec: str, orders: str, out: Path) -> Path:
    done = subprocess.run(["bash", str(SCRIPTS / "export_policy.sh"), spec, "--orders", orders, "--format", "onnx",
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def lm_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _export("cdsc", "LM", tmp_path_factory.mktemp("onnx") / "cdsc_LM")


def _core_probabilities(actor: MaskedActor, x: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """π̂ as the compiled core computes it (mlp.cpp): softmax of its float32 logits in float64, masked, renormalised."""
    z = actor.logits(x).astype(np.float64)
    p = np.exp(z - z.max(axis=1, keepdims=True))
    q = np.where(masks != 0, p / p.sum(axis=1, keepdims=True), 0.0)
    return q / q.sum(axis=1, keepdims=True)


@pytest.mark.parametrize("orders_name", ["LM", "HM"])
def test_probabilities_match_the_core_on_every_input_of_a_bag(orders_name: str, tmp_path: Path,
                                                              lm_onnx: Path) -> None:
    orders = load_orders(orders_name)
    checkpoint = bundled_checkpoint("cdsc", orders)
    files = lm_onnx if orders_name == "LM" else _export("cdsc", orders_name, tmp_path / "onnx")
    with Collector(CollectorConfig(orders=orders_name)) as collector:
        collector.collect(resolve("cdsc", orders), [3], tmp_path / "bag")
    dataset, actors = read_dataset(tmp_path / "bag"), read_checkpoint(checkpoint).actors
    for agent in AgentId:
        recorded = dataset.agent(agent)
        x, masks = recorded.actor_input, recorded.mask
        assert len(x) > 10, f"{agent.name}: too few decisions in the bag"
        session = onnxruntime.InferenceSession(str(files / f"{agent.name}.onnx"), providers=["CPUExecutionProvider"])
        probabilities, logits = session.run(None, {"actor_input": x.astype(np.float32),
                                                   "mask": masks.astype(np.float32)})
        core = MaskedActor(actors[agent.name])
        core_logits = core.logits(x)
        # float32 logits reach ~45 (spacing 3.8e-6) and every float32 evaluation rounds differently (the core's
        # own differs from an exact one by ~1e-5), so the bound is float32 spacings of the row's largest logit
        scale = np.spacing(np.abs(core_logits).max(axis=1, keepdims=True))
        logit_error = np.abs(logits.astype(np.float64) - core_logits)
        assert np.all(logit_error <= 32 * scale), f"{orders_name} {agent.name}: {(logit_error / scale).max()} spacings"
        # π̂ within 1e-6 plus what those logit differences move it by at most (|Δπ̂| ≤ ½·max|Δz|)
        bound = 1e-6 + 0.5 * logit_error.max(axis=1, keepdims=True)
        probability_error = np.abs(probabilities - _core_probabilities(core, x, masks))
        assert np.all(probability_error <= bound), f"{orders_name} {agent.name}: {probability_error.max()}"
        assert np.mean(probability_error <= 1e-6) > 0.99, f"{orders_name} {agent.name}"
        assert np.all(probabilities[masks == 0] == 0)


def test_the_files_carry_the_source_and_the_sizes(lm_onnx: Path) -> None:
    orders = load_orders("LM")
    ours = resolve("cdsc", orders)
    exported = resolve(f"onnx:{lm_onnx}", orders)
    for agent, name in enumerate(AGENT_NAMES):
        model = onnx.load(lm_onnx / f"{name}.onnx")
        props = {prop.key: prop.value for prop in model.metadata_props}
        assert props["policy_id"] == ours[agent].policy_id
        assert (props["agent"], props["framework"], props["orders"]) == (name, "cdsc", "LM")
        assert props["orders_sha256"] == orders.sha256
        assert int(props["input_dim"]) == ours[agent].actor.input_dim
        assert int(props["n_actions"]) == ours[agent].actor.n_actions
        assert props["hidden"] == "128"
        assert [node.op_type for node in model.graph.node] == ["Gemm", "Tanh", "Gemm", "Tanh", "Gemm", "Softmax",
                                                               "Mul", "ReduceSum", "Div"]
        assert exported[agent].policy_id == f"onnx:{ours[agent].policy_id}"
    assert resolve(f"onnx:{lm_onnx}:greedy", orders)[0].policy_id == f"onnx:{ours[0].policy_id}:greedy"


def _episode(sim: Simulator, policy, seed: int) -> tuple[int, list[tuple[int, int, int]]]:
    decisions: list[tuple[int, int, int]] = []
    end = run_episode(sim, policy, seed, lambda request, action, log_prob: decisions.append(
        (request.k, int(request.agent), action)))
    return end.t_end, decisions


def test_greedy_episodes_are_those_of_cdsc_greedy(lm_onnx: Path) -> None:
    orders = load_orders("LM")
    sim = Simulator(orders)
    ours, exported = resolve("cdsc:greedy", orders), resolve(f"onnx:{lm_onnx}:greedy", orders)
    for seed in range(1, 33):
        assert _episode(sim, exported, seed) == _episode(sim, ours, seed), f"seed {seed}"


def test_sampled_makespans_have_the_distribution_of_cdsc(lm_onnx: Path) -> None:
    """64 seeds to keep the suite quick (the 192 of the issue: results/onnx_policy.md); both policies draw the same
    u, so an episode differs only where u falls within ~1e-6 of a step of π̂'s CDF."""
    runner = EpisodeRunner(load_orders("LM"))
    seeds = range(1, 65)
    ours = [end.t_end for end in runner.run("cdsc", seeds)]
    exported = [end.t_end for end in runner.run(f"onnx:{lm_onnx}", seeds)]
    assert len(set(exported)) > 10, "sampling gave (nearly) one makespan"
    assert sum(a == b for a, b in zip(exported, ours)) >= 0.9 * len(seeds)
    assert stats.ttest_ind(exported, ours, equal_var=False).pvalue > 0.05


def test_files_made_for_other_orders_are_refused_naming_both(lm_onnx: Path, tmp_path: Path) -> None:
    hm = load_orders("HM")
    with pytest.raises(PolicyError) as refused:
        resolve(f"onnx:{lm_onnx}", hm)
    message = str(refused.value)
    assert "order set LM" in message and "order set in use is HM" in message
    assert load_orders("LM").sha256[:12] in message and hm.sha256[:12] in message
    done = subprocess.run(["bash", str(SCRIPTS / "evaluate.sh"), "--policy", f"onnx:{lm_onnx}", "--orders", "HM",
                           "--episodes", "2", "--json", str(tmp_path / "out.json")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "order set LM" in done.stderr and "order set in use is HM" in done.stderr
    assert not (tmp_path / "out.json").exists()


def test_onnxruntime_is_imported_only_for_onnx_policies(lm_onnx: Path) -> None:
    probe = ("import sys; from aope_agents.policies.registry import resolve; from aope_sim_node.sim.orders import"
             " load_orders; orders = load_orders('LM'); resolve('cdsc', orders); resolve('random:0', orders);"
             " before = 'onnxruntime' in sys.modules or 'onnx' in sys.modules;"
             f" resolve('onnx:{lm_onnx}', orders); print(before, 'onnxruntime' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "True"]


def test_evaluate_sh_runs_an_onnx_policy_greedy_as_cdsc_greedy(lm_onnx: Path, tmp_path: Path) -> None:
    episodes = []
    for index, spec in enumerate(("cdsc:greedy", f"onnx:{lm_onnx}:greedy")):
        out = tmp_path / f"{index}.json"
        done = subprocess.run(["bash", str(SCRIPTS / "evaluate.sh"), "--policy", spec, "--orders", "LM",
                               "--episodes", "4", "--json", str(out)], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        result = json.loads(out.read_text())
        episodes.append([(episode["seed"], episode["t_end"]) for episode in result["episodes"]])
    assert len(episodes[0]) == 4 and episodes[1] == episodes[0]
    assert result["policies"]["FR"]["spec"] == f"onnx:{lm_onnx}:greedy"


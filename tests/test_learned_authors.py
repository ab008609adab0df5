"""Interoperability with the authors' code: export_policy.sh writes their files, which load strictly into module
classes declared here from §16.1 (learned_support), and `authors:DIR` plays them — or the latest files of one of
their training logs — with the same actions as the checkpoint."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from learned_support import Actor, ActorCritic, Critic, make_checkpoint

from aope_agents.learned.checkpoint import CheckpointDims, CheckpointError, read_checkpoint
from aope_agents.learned.export import main as export_main
from aope_agents.policies.errors import PolicySpecError
from aope_agents.policies.registry import resolve
from aope_agents.rollout.episode import run_episode
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.simulator import Simulator


@pytest.fixture(scope="module")
def lm() -> OrderSet:
    return load_orders("LM")


def _export(tmp_path: Path, lm: OrderSet, framework: str) -> tuple[Path, Path]:
    checkpoint, out = tmp_path / f"{framework}_ckpt", tmp_path / f"{framework}_authors"
    make_checkpoint(checkpoint, lm, framework, seed=4, output_gain=1.0)
    assert export_main([f"ckpt:{checkpoint}", "--orders", "LM", "--format", "authors", "--out", str(out)]) == 0
    return checkpoint, out


def _strict_load(module: torch.nn.Module, path: Path) -> None:
    state_dict = torch.load(path, weights_only=True)
    assert all(value.dtype == torch.float32 for value in state_dict.values())
    module.load_state_dict(state_dict, strict=True)


def test_cdsc_export_is_the_authors_layout(tmp_path: Path, lm: OrderSet) -> None:
    checkpoint, out = _export(tmp_path, lm, "cdsc")
    dims = CheckpointDims.of(lm)
    assert sorted(p.name for p in out.iterdir()) == sorted([*(f"model_{n}.pt" for n in AGENT_NAMES), "model_critic.pt"])
    saved = read_checkpoint(checkpoint)
    for agent, name in enumerate(AGENT_NAMES):
        actor = Actor(dims.actor_input[agent], dims.n_actions[agent])
        _strict_load(actor, out / f"model_{name}.pt")
        assert all(np.array_equal(actor.state_dict()[k].numpy(), v) for k, v in saved.actors[name].items())
    critic = Critic(dims.global_state)
    _strict_load(critic, out / "model_critic.pt")
    assert all(np.array_equal(critic.state_dict()[k].numpy(), v) for k, v in saved.critics["shared"].items())


@pytest.mark.parametrize(("framework", "global_critic"), [("cdic", True), ("ilgr", False)])
def test_il_export_is_one_actor_critic_per_agent(tmp_path: Path, lm: OrderSet, framework: str,
                                                 global_critic: bool) -> None:
    checkpoint, out = _export(tmp_path, lm, framework)
    dims = CheckpointDims.of(lm)
    assert sorted(p.name for p in out.iterdir()) == sorted(f"model_{n}.pt" for n in AGENT_NAMES)
    saved = read_checkpoint(checkpoint)
    for agent, name in enumerate(AGENT_NAMES):
        critic_in = dims.global_state if global_critic else dims.actor_input[agent]
        module = ActorCritic(dims.actor_input[agent], dims.n_actions[agent], critic_in)
        _strict_load(module, out / f"model_{name}.pt")
        assert list(torch.load(out / f"model_{name}.pt", weights_only=True))[:6] == list(saved.actors[name])
        assert all(np.array_equal(module.state_dict()[k].numpy(), v) for k, v in saved.critics[name].items())


@pytest.mark.parametrize("framework", ["cdsc", "illr"])
def test_authors_dir_plays_like_the_checkpoint(tmp_path: Path, lm: OrderSet, framework: str) -> None:
    checkpoint, out = _export(tmp_path, lm, framework)
    ours, theirs = resolve(f"ckpt:{checkpoint}", lm), resolve(f"authors:{out}", lm)
    for agent in AgentId:
        assert theirs[agent].policy_id == "authors:LM@" + ours[agent].policy_id.split("@")[1]
    sim = Simulator(lm)
    for seed in (3, 4):
        runs = []
        for joint in (ours, theirs):
            answers: list[tuple[int, float]] = []
            end = run_episode(sim, joint, seed, lambda r, a, p: answers.append((a, p)))
            runs.append((end, answers))
        assert runs[0] == runs[1]
    assert theirs.provenance["FR"]["path"] == str(out)


def test_authors_files_in_torchs_format_before_1_6_load_too(tmp_path: Path, lm: OrderSet) -> None:
    checkpoint, out = _export(tmp_path, lm, "illr")
    for name in AGENT_NAMES:
        path = out / f"model_{name}.pt"
        torch.save(torch.load(path, weights_only=True), path, _use_new_zipfile_serialization=False)
        assert not zipfile.is_zipfile(path)
    ours, theirs = resolve(f"ckpt:{checkpoint}", lm), resolve(f"authors:{out}", lm)
    assert [p.policy_id.split("@")[1] for p in theirs.policies] == [p.policy_id.split("@")[1] for p in ours.policies]


def test_authors_training_log_takes_the_latest_episode(tmp_path: Path, lm: OrderSet) -> None:
    _, first = _export(tmp_path / "a", lm, "cdsc")
    _, second = _export(tmp_path / "b", lm, "ilgr")
    log = tmp_path / "log"
    log.mkdir()
    for name in AGENT_NAMES:
        shutil.copy(first / f"model_{name}.pt", log / f"model_{name}_rs1_ts2_ep900.pt")
        shutil.copy(second / f"model_{name}.pt", log / f"model_{name}_rs1_ts2_ep1000.pt")
    shutil.copy(first / "model_critic.pt", log / "model_critic_rs1_ts2_ep1000.pt")
    assert resolve(f"authors:{log}", lm).name == resolve(f"authors:{second}", lm).name
    (log / "model_PR2_rs1_ts2_ep1000.pt").unlink()
    assert resolve(f"authors:{log}", lm).name == resolve(f"authors:{first}", lm).name  # 900 is the latest of all four
    shutil.copy(first / "model_FR.pt", log / "model_FR_rs5_ts2_ep10.pt")
    with pytest.raises(CheckpointError, match=r"several training logs \(rs, ts\) = \[\(1, 2\), \(5, 2\)\]"):
        resolve(f"authors:{log}", lm)


def test_authors_errors(tmp_path: Path, lm: OrderSet, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint, out = _export(tmp_path, lm, "cdsc")
    with pytest.raises(CheckpointError, match=r"maps 50 inputs to 42 actions, but FR on the order set HM has 49 inputs"):
        resolve(f"authors:{out}", load_orders("HM"))
    (out / "model_PC.pt").unlink()
    with pytest.raises(CheckpointError, match=r"expected model_FR.pt, .* \(found model_FR.pt, model_PR1.pt"):
        resolve(f"authors:{out}", lm)
    torch.save({"actor.0.weight": torch.zeros(3)}, out / "model_PC.pt")
    with pytest.raises(CheckpointError, match=r"model_PC.pt: expected an Actor or ActorCritic state_dict"):
        resolve(f"authors:{out}", lm)
    with pytest.raises(PolicySpecError, match="authors needs the directory"):
        resolve("authors", lm)
    assert export_main([f"ckpt:{checkpoint}", "--orders", "LM", "--out", str(out)]) == 2
    assert "model_FR.pt, model_PC.pt, model_PR1.pt, model_PR2.pt, model_critic.pt already exist" in capsys.readouterr().err
    assert export_main([f"ckpt:{checkpoint}:greedy", "--orders", "LM", "--out", str(tmp_path / "x")]) == 2
    assert "cannot export" in capsys.readouterr().err
    assert export_main([f"ckpt:{checkpoint}", "--orders", "HM", "--out", str(tmp_path / "x")]) == 2
    assert "order set in use is HM" in capsys.readouterr().err and not (tmp_path / "x").exists()

"""Bundled policies: every directory of aope_agents/learned/bundled/ is a checkpoint that fits its order set, the
framework spec resolves to it with the ids of its weights, and the README there says where it came from; the
`--format checkpoint` export that makes them keeps the networks and ids and drops the trainer's state."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from learned_support import random_networks

from aope_agents.learned.checkpoint import CheckpointMeta, read_checkpoint, write_checkpoint
from aope_agents.learned.export import main as export_main
from aope_agents.learned.policy import BUNDLED_DIR
from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AGENT_NAMES
from aope_sim_node.sim.orders import load_orders

BUNDLED = sorted(entry for entry in BUNDLED_DIR.iterdir() if entry.is_dir())


def test_cdsc_is_bundled_for_lm() -> None:
    assert BUNDLED_DIR / "cdsc_LM" in BUNDLED


@pytest.mark.parametrize("directory", BUNDLED, ids=[entry.name for entry in BUNDLED])
def test_a_bundled_policy_is_the_checkpoint_its_name_says(directory: Path) -> None:
    framework, _, orders_name = directory.name.rpartition("_")
    checkpoint = read_checkpoint(directory)
    assert (checkpoint.meta.framework, checkpoint.meta.orders) == (framework, orders_name)
    assert checkpoint.extra_files == ()  # acting weights and critics only: no trainer state
    orders = load_orders(orders_name)
    for spec, suffix in ((framework, ""), (f"{framework}:greedy", ":greedy")):
        policies = resolve(spec, orders)
        assert [policy.policy_id for policy in policies.policies] == [
            f"{framework}:{orders_name}@{checkpoint.meta.weights_sha256[name][:8]}{suffix}" for name in AGENT_NAMES]
        assert policies.provenance["FR"]["path"] == str(directory)
    readme = (BUNDLED_DIR / "README.md").read_text(encoding="utf-8")
    assert f"`{directory.name}/`" in readme and f"iteration {checkpoint.meta.iteration}" in readme


def test_checkpoint_export_keeps_networks_and_ids_and_drops_the_trainer_state(tmp_path: Path,
                                                                              capsys: pytest.CaptureFixture[str]) -> None:
    lm = load_orders("LM")
    actors, critics = random_networks(lm, "illr", 7)
    meta = CheckpointMeta.for_orders("illr", lm, hyper_parameters={"lr_actor": 3e-4}, iteration=75, seed=7,
                                     code_revision="abc")
    write_checkpoint(tmp_path / "source", meta, {name: module.state_dict() for name, module in actors.items()},
                     {name: module.state_dict() for name, module in critics.items()},
                     extra={"trainer_state.pt": {"step": torch.tensor(3)}})
    out = tmp_path / "bundled" / "illr_LM"
    argv = [f"ckpt:{tmp_path / 'source'}", "--orders", "LM", "--format", "checkpoint", "--out", str(out)]
    assert export_main(argv) == 0
    source, copy = read_checkpoint(tmp_path / "source"), read_checkpoint(out)
    assert source.extra_files == ("trainer_state.pt",) and copy.extra_files == ()
    assert (copy.meta.iteration, copy.meta.seed, copy.meta.code_revision) == (75, 7, "abc")
    assert copy.meta.weights_sha256 == source.meta.weights_sha256
    for networks in ("actors", "critics"):
        for name, state_dict in getattr(source, networks).items():
            assert all(np.array_equal(getattr(copy, networks)[name][key], value) for key, value in state_dict.items())
    assert ([p.policy_id for p in resolve(f"ckpt:{out}", lm).policies]
            == [p.policy_id for p in resolve(f"ckpt:{tmp_path / 'source'}", lm).policies])
    capsys.readouterr()
    assert export_main(argv) == 2  # never over an existing directory
    assert f"{out} already exists" in capsys.readouterr().err

"""The checkpoint format (aope_agents.learned.checkpoint): round trip, run directories, the selectors, atomic
overwrite, and the errors — a missing file, wrong sizes, another order set, a bad @iter=, no bundled policy."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from learned_support import make_checkpoint, random_networks

from aope_agents.learned.checkpoint import (
    SHARED_CRITIC,
    CheckpointError,
    CheckpointMeta,
    RunCheckpoints,
    actor_keys,
    check_fits,
    read_checkpoint,
    resolve_checkpoint,
    weights_sha256,
    write_checkpoint,
)
from aope_agents.policies.errors import PolicySpecError
from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.orders import generate_orders, load_orders


@pytest.fixture(scope="module")
def lm():
    return load_orders("LM")


def _state_dicts(orders, framework, seed=0):
    actors, critics = random_networks(orders, framework, seed)
    return ({name: module.state_dict() for name, module in actors.items()},
            {name: module.state_dict() for name, module in critics.items()})


def _meta(orders, framework="cdsc", iteration=0):
    return CheckpointMeta.for_orders(framework, orders, hyper_parameters={"lr_actor": 3e-4, "epochs": 5},
                                     iteration=iteration, seed=3, code_revision="abc")


@pytest.mark.parametrize("framework", ["cdsc", "cdic", "illr"])
def test_round_trip(tmp_path: Path, lm, framework: str) -> None:
    actors, critics = _state_dicts(lm, framework)
    written = write_checkpoint(tmp_path / "c", _meta(lm, framework, 7), actors, critics,
                               extra={"trainer_state.pt": {"step": torch.tensor(3)}})
    files = sorted(p.name for p in (tmp_path / "c").iterdir())
    critic_files = ["critic.pt"] if framework == "cdsc" else [f"critic_{n}.pt" for n in AGENT_NAMES]
    assert files == sorted([*(f"actor_{n}.pt" for n in AGENT_NAMES), *critic_files, "meta.json", "trainer_state.pt"])
    checkpoint = read_checkpoint(tmp_path / "c")
    assert checkpoint.meta == written and written.iteration == 7 and written.created
    assert written.hyper_parameters == {"lr_actor": 3e-4, "epochs": 5} and written.orders_sha256 == lm.sha256
    for name in AGENT_NAMES:
        assert list(checkpoint.actors[name]) == list(actor_keys())
        assert all(np.array_equal(checkpoint.actors[name][k], v.numpy()) for k, v in actors[name].items())
        assert written.weights_sha256[name] == weights_sha256(actors[name])
    for key, critic in critics.items():
        assert all(np.array_equal(checkpoint.critics[key][k], v.numpy()) for k, v in critic.items())
    assert set(checkpoint.critics) == ({SHARED_CRITIC} if framework == "cdsc" else set(AGENT_NAMES))
    assert checkpoint.extra_files == ("trainer_state.pt",)
    assert checkpoint.load_extra("trainer_state.pt")["step"].item() == 3
    meta_json = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert meta_json["dims"] == {"actor_input": [50, 45, 31, 124], "n_actions": [42, 16, 3, 4], "global_state": 242}


def test_weights_sha256_is_over_float32_bytes_in_key_order(lm) -> None:
    actors, _ = _state_dicts(lm, "cdsc")
    fr = actors["FR"]
    as_double = {key: value.double() for key, value in fr.items()}
    assert weights_sha256(as_double) == weights_sha256(fr)
    reordered = dict(reversed(list(fr.items())))
    assert weights_sha256(reordered) != weights_sha256(fr)


def test_overwrite_is_atomic_and_leaves_nothing_behind(tmp_path: Path, lm) -> None:
    first = make_checkpoint(tmp_path / "c", lm, seed=1)
    second = make_checkpoint(tmp_path / "c", lm, seed=2)
    assert first.weights_sha256 != second.weights_sha256
    assert read_checkpoint(tmp_path / "c").meta.weights_sha256 == second.weights_sha256
    assert [p.name for p in tmp_path.iterdir()] == ["c"]


def test_reading_while_the_directory_is_rewritten(tmp_path: Path, lm) -> None:
    """A reader of `latest` while a trainer replaces it gets one whole checkpoint or the other, never a mix."""
    networks = [_state_dicts(lm, "cdsc", seed) for seed in (1, 2)]
    written = [write_checkpoint(tmp_path / "c", _meta(lm, iteration=i), *networks[i]) for i in (0, 1)]
    stop = threading.Event()

    def rewrite() -> None:
        i = 0
        while not stop.is_set():
            write_checkpoint(tmp_path / "c", _meta(lm, iteration=i % 2), *networks[i % 2])
            i += 1

    writer = threading.Thread(target=rewrite)
    writer.start()
    try:  # at least 12 reads, and on until both versions were read (a loaded machine can slow the writer a lot)
        seen, reads, deadline = set(), 0, time.monotonic() + 60
        while (reads < 12 or seen != {0, 1}) and time.monotonic() < deadline:
            checkpoint = read_checkpoint(tmp_path / "c")
            assert checkpoint.meta.weights_sha256 == written[checkpoint.meta.iteration].weights_sha256
            seen.add(checkpoint.meta.iteration)
            reads += 1
    finally:
        stop.set()
        writer.join()
    assert seen == {0, 1}


CHECKPOINT_EVERY = 25
"""the trainer's periodic checkpoints in this test (the paper's)"""


def test_run_directory_and_selectors(tmp_path: Path, lm) -> None:
    run = RunCheckpoints(tmp_path / "run")
    actors, critics = _state_dicts(lm, "cdsc")
    for iteration in (CHECKPOINT_EVERY - 1, CHECKPOINT_EVERY, CHECKPOINT_EVERY + 1):
        written = run.save(_meta(lm, iteration=iteration), actors, critics, best=iteration == CHECKPOINT_EVERY,
                           periodic=iteration % CHECKPOINT_EVERY == 0)
        assert (run.path("latest") in written) and (run.path(iteration) in written) == (iteration % 25 == 0)
    assert run.iterations() == [CHECKPOINT_EVERY]
    assert resolve_checkpoint(str(tmp_path / "run")) == run.path("latest")
    assert read_checkpoint(resolve_checkpoint(str(tmp_path / "run"))).meta.iteration == CHECKPOINT_EVERY + 1
    assert read_checkpoint(resolve_checkpoint(f"{tmp_path / 'run'}@best")).meta.iteration == CHECKPOINT_EVERY
    assert resolve_checkpoint(f"{tmp_path / 'run'}@iter={CHECKPOINT_EVERY}") == run.path(CHECKPOINT_EVERY)
    assert resolve_checkpoint(str(run.path("best"))) == run.path("best")
    with pytest.raises(CheckpointError, match=r"has no checkpoint iter_000050 \(it has: best, iter_000025, latest\)"):
        resolve_checkpoint(f"{tmp_path / 'run'}@iter=50")
    with pytest.raises(CheckpointError, match=r"unknown selector @iter=x: expected @best or @iter=N"):
        resolve_checkpoint(f"{tmp_path / 'run'}@iter=x")
    with pytest.raises(CheckpointError, match="selects among a run's checkpoints"):
        resolve_checkpoint(f"{run.path('best')}@best")
    with pytest.raises(CheckpointError, match="does not exist"):
        resolve_checkpoint(str(tmp_path / "nowhere"))


def test_read_errors_name_file_and_key(tmp_path: Path, lm) -> None:
    make_checkpoint(tmp_path / "c", lm)
    (tmp_path / "c" / "critic.pt").unlink()
    with pytest.raises(CheckpointError, match=r"critic\.pt: missing"):
        read_checkpoint(tmp_path / "c")
    make_checkpoint(tmp_path / "d", lm)
    state_dict = torch.load(tmp_path / "d" / "actor_PC.pt", weights_only=True)
    state_dict["actor.0.weight"] = state_dict["actor.0.weight"][:, :44].contiguous()
    torch.save(state_dict, tmp_path / "d" / "actor_PC.pt")
    with pytest.raises(CheckpointError, match=r"actor_PC\.pt: actor\.0\.weight has shape \[128, 44\], the metadata"
                                              r" needs \[128, 45\]"):
        read_checkpoint(tmp_path / "d")
    make_checkpoint(tmp_path / "e", lm)
    other = torch.load(tmp_path / "d" / "actor_FR.pt", weights_only=True)
    other["actor.4.bias"] += 1.0
    torch.save(other, tmp_path / "e" / "actor_FR.pt")
    with pytest.raises(CheckpointError, match=r"actor_FR\.pt: weights_sha256 .* differs"):
        read_checkpoint(tmp_path / "e")
    (tmp_path / "f").mkdir()
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        read_checkpoint(tmp_path / "f")


def test_write_errors(tmp_path: Path, lm) -> None:
    actors, critics = _state_dicts(lm, "cdsc")
    with pytest.raises(CheckpointError, match=r"framework cdic needs the critics \['FR', 'PC', 'PR1', 'PR2'\]"):
        write_checkpoint(tmp_path / "c", _meta(lm, "cdic"), actors, critics)
    bad = {**actors, "PR1": {**actors["PR1"], "actor.4.weight": torch.zeros(4, 128)}}
    with pytest.raises(CheckpointError, match=r"actor PR1: actor\.4\.weight has shape \[4, 128\], the metadata needs"
                                              r" \[3, 128\]"):
        write_checkpoint(tmp_path / "c", _meta(lm), bad, critics)
    with pytest.raises(CheckpointError, match="extra file name 'meta.json' is taken"):
        write_checkpoint(tmp_path / "c", _meta(lm), actors, critics, extra={"meta.json": 1})
    assert not (tmp_path / "c").exists()
    with pytest.raises(CheckpointError, match="framework must be one of"):
        CheckpointMeta.for_orders("ppo", lm, hyper_parameters={}, iteration=0, seed=0, code_revision="")


def test_check_fits_names_both_order_sets(tmp_path: Path, lm) -> None:
    meta = make_checkpoint(tmp_path / "c", lm)
    check_fits(meta, lm)
    look_alike = generate_orders("low-mix", 3)  # LM's sizes, other data: the orders id must catch it
    with pytest.raises(CheckpointError, match=r"trained on LM \(sha256 78fbfa39cd4c…, actor inputs \[50, 45, 31, 124\]"
                                              r".*order set in use is generated:low-mix:3"):
        check_fits(meta, look_alike)
    with pytest.raises(CheckpointError, match=r"order set in use is HM .*actor inputs \[49, 124, 31, 124\], actions"
                                              r" \[41, 95, 3, 4\], global state 320"):
        resolve(f"ckpt:{tmp_path / 'c'}", load_orders("HM"))


def test_policy_specs(tmp_path: Path, lm) -> None:
    make_checkpoint(tmp_path / "run" / "checkpoints" / "latest", lm, seed=5)
    make_checkpoint(tmp_path / "run" / "checkpoints" / "iter_000025", lm, seed=6, iteration=25)
    latest = resolve(f"ckpt:{tmp_path / 'run'}", lm)
    at_25 = resolve(f"ckpt:{tmp_path / 'run'}@iter=25:greedy", lm)
    assert latest[AgentId.PC].policy_id != at_25[AgentId.PC].policy_id.removesuffix(":greedy")
    assert at_25[AgentId.PC].policy_id.endswith(":greedy")
    assert at_25.provenance["PC"] == {"policy_id": at_25[AgentId.PC].policy_id,
                                      "spec": f"ckpt:{tmp_path / 'run'}@iter=25:greedy",
                                      "path": str(tmp_path / "run" / "checkpoints" / "iter_000025")}
    mixed = resolve(f"pc=ckpt:{tmp_path / 'run'}@iter=25,default=first-valid", lm)
    assert mixed[AgentId.FR].policy_id == "first-valid" and mixed[AgentId.PC].policy_id.startswith("cdsc:LM@")
    assert "spec" not in mixed.provenance["FR"]
    with pytest.raises(PolicySpecError, match="needs the order set in use"):
        resolve(f"ckpt:{tmp_path / 'run'}")
    with pytest.raises(PolicySpecError,
                       match=r"no illr policy is bundled for the order set generated:low-mix:3 .*bundled: .*cdic_HM"):
        resolve("illr:greedy", load_orders("generated:low-mix:3"))
    with pytest.raises(PolicySpecError, match="takes only the suffix :greedy"):
        resolve("cdic:fast", lm)
    with pytest.raises(PolicySpecError, match="ckpt needs a checkpoint or run directory"):
        resolve("ckpt", lm)

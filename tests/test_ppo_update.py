"""The PPO update on real collected data: the compiled update (both of its builds) gives the reference's numbers
for every framework and refuses bad arrays by name, a learner's critic loss falls on fixed data, a resumed learner
continues bit for bit, and the config's presets and checks."""

from __future__ import annotations

import ast
import copy
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AgentId
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.simulator import Dimensions
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import Dataset, read_dataset
from aope_trainer.ppo.config import FRAMEWORKS, PPOConfig, make_config, preset_differences
from aope_trainer.ppo import _ppo
from aope_trainer.ppo.learner import Learner
from aope_trainer.ppo.update import (
    ActorData,
    CriticData,
    Networks,
    UpdateData,
    critic_values,
    draw_plan,
    fast_update,
    reference_update,
)


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Dataset]:
    """Random LM episodes: two (several minibatches per agent) and one (FR has fewer than 64 decisions)."""
    root = tmp_path_factory.mktemp("ppo")
    with Collector(CollectorConfig(orders="LM", workers=1, lockstep=4)) as collector:
        collector.collect(resolve("random"), [1, 2], out=root / "two")
        collector.collect(resolve("random"), [4], out=root / "one")
    return {name: read_dataset(root / name) for name in ("two", "one")}


@pytest.fixture(scope="module")
def dims(lm: OrderSet) -> Dimensions:
    return Dimensions(lm)


def _double(nets: Networks, config: PPOConfig) -> Networks:
    """A float64 copy of the networks with fresh Adam optimisers (float64 keeps rounding far below the tolerance,
    so the comparison sees the algorithm: in float32 Adam's first steps, ≈ lr·sign(g), amplify rounding noise of
    gradients near 0 to ~1e-4)."""
    actors = {a: copy.deepcopy(m).double() for a, m in nets.actors.items()}
    critics = {k: copy.deepcopy(m).double() for k, m in nets.critics.items()}

    def adam(module: torch.nn.Module, lr: float) -> torch.optim.Adam:
        return torch.optim.Adam(module.parameters(), lr=lr, betas=(config.adam_beta1, config.adam_beta2),
                                eps=config.adam_eps)

    return Networks(actors, critics, {a: adam(m, config.lr_actor) for a, m in actors.items()},
                    {k: adam(m, config.lr_critic) for k, m in critics.items()})


def _as_double(data: UpdateData) -> UpdateData:
    return UpdateData(
        data.framework,
        {a: ActorData(d.inputs.astype(np.float64), d.masks.astype(np.float64), d.actions,
                      d.old_log_probs.astype(np.float64), d.advantages.astype(np.float64))
         for a, d in data.actors.items()},
        {k: CriticData(d.inputs.astype(np.float64), d.returns.astype(np.float64)) for k, d in data.critics.items()},
    )


def _assert_same_state(a: Networks, b: Networks, atol: float) -> None:
    for kind in ("actors", "critics"):
        for key, module in getattr(a, kind).items():
            for (name, x), y in zip(module.state_dict().items(), getattr(b, kind)[key].state_dict().values()):
                np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=0, atol=atol, err_msg=f"{kind} {key} {name}")
    for kind in ("actor_optimizers", "critic_optimizers"):
        for key, optimizer in getattr(a, kind).items():
            state_a, state_b = optimizer.state_dict()["state"], getattr(b, kind)[key].state_dict()["state"]
            assert state_a.keys() == state_b.keys()
            for index, entry in state_a.items():
                assert float(entry["step"]) == float(state_b[index]["step"]) > 0
                for moment in ("exp_avg", "exp_avg_sq"):
                    scale = max(1.0, float(entry[moment].abs().max()))
                    np.testing.assert_allclose(entry[moment].numpy(), state_b[index][moment].numpy(), rtol=0,
                                               atol=atol * scale, err_msg=f"{kind} {key} {index} {moment}")


def _assert_same_diagnostics(a: dict[str, float], b: dict[str, float], rtol: float) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=rtol, atol=1e-9, err_msg=key)


KERNELS = ["portable"] + (["avx2"] if _ppo.best_kernels() == "avx2" else [])
"""the compiled update's builds that run here (the fallback always)"""


@pytest.mark.parametrize(("framework", "ent_coef", "bag"), [(f, 0.0, "two") for f in FRAMEWORKS] + [
    ("cdsc", 0.01, "two"), ("illr", 0.01, "one"), ("cdsc", 0.0, "one"), ("cdic", 0.0, "one")])
def test_fast_update_equals_the_reference(bags: dict[str, Dataset], dims: Dimensions, framework: str, ent_coef: float,
                                          bag: str) -> None:
    # one bag epoch per round keeps the float64 reference fast; "one" runs two epochs (two shuffles of FR's < 64)
    epochs = 1 if bag == "two" else 2
    config = replace(make_config(framework, "tiny"), epochs=epochs, critic_epochs=epochs, ent_coef=ent_coef)
    learner = Learner(framework, dims, config, seed=5)
    data = _as_double(learner.prepare(bags[bag])[0])
    reference = _double(learner.nets, config)
    fast = {kernels: _double(learner.nets, config) for kernels in KERNELS}
    for round_ in range(2):  # the second round starts from Adam state written by each implementation
        plan = draw_plan(data, config, np.random.default_rng(round_))
        if bag == "two":
            assert min(len(p) for p in plan.actors.values()) >= 1 and max(len(p) for p in plan.critics.values()) >= 5
        else:
            n_fr = len(data.actors[AgentId.FR])
            assert n_fr < 64 and plan.actors[AgentId.FR].shape == (2, n_fr)
        expected = reference_update(reference, data, plan, config)
        for kernels, nets in fast.items():
            got = fast_update(nets, data, plan, config, threads=1 + round_, kernels=kernels)
            _assert_same_state(nets, reference, atol=1e-5)
            _assert_same_diagnostics(got, expected, rtol=1e-5)


@pytest.mark.parametrize("kernels", KERNELS)
def test_compiled_critic_values_are_the_modules(dims: Dimensions, kernels: str) -> None:
    """The learner's values at collection time: torch's forward pass (to rounding), the same bits on any split."""
    critic = Learner("cdsc", dims, make_config("cdsc", "tiny"), seed=3).nets.critics["shared"]
    inputs = np.random.default_rng(1).standard_normal((1001, dims.global_state)).astype(np.float32)
    with torch.no_grad():
        expected = critic(torch.from_numpy(inputs)).squeeze(-1).numpy()
        expected64 = critic.double()(torch.from_numpy(inputs.astype(np.float64))).squeeze(-1).numpy()
    got64 = critic_values(critic, inputs.astype(np.float64), kernels=kernels)
    np.testing.assert_allclose(got64, expected64, rtol=1e-12, atol=1e-12)
    critic.float()
    got = critic_values(critic, inputs, kernels=kernels)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert np.array_equal(got, critic_values(critic, inputs, threads=1, kernels=kernels))


def _chain_arrays(dtype: type = np.float32) -> dict[str, Any]:
    """The arguments of a valid actor_chain call: in 5, hidden 8, 3 actions, 6 rows, 2 steps of 3."""
    rng = np.random.default_rng(0)
    shapes = [(8, 5), (8,), (8, 8), (8,), (3, 8), (3,)]
    return dict(
        params=[rng.standard_normal(shape).astype(dtype) for shape in shapes],
        exp_avgs=[np.zeros(shape, dtype) for shape in shapes], exp_avg_sqs=[np.zeros(shape, dtype) for shape in shapes],
        adam_steps=0, lr=1e-3, beta1=0.9, beta2=0.999, eps=1e-8, inputs=rng.standard_normal((6, 5)).astype(dtype),
        plan=np.array([[0, 1, 2], [3, 4, 5]]), masks=np.ones((6, 3), dtype), actions=np.array([0, 1, 2, 0, 1, 2]),
        old_log_probs=np.full(6, -1.1, dtype), advantages=rng.standard_normal(6).astype(dtype), clip=0.2,
        ent_coef=0.0, record=np.zeros((2, 3), dtype))


@pytest.mark.parametrize(("change", "message"), [
    ({"inputs": np.zeros((6, 5))}, "actor_chain: inputs has dtype float64, expected float32"),
    ({"inputs": np.zeros((6, 4), np.float32)}, r"actor_chain: inputs has shape \(6, 4\), expected \(6, 5\)"),
    ("exp_avgs", r"actor_chain: exp_avgs\[2\] \(layer 2 weight\) has shape \(8, 7\), expected \(8, 8\)"),
    ({"masks": np.ones((6, 4), np.float32)}, r"actor_chain: masks has shape \(6, 4\), expected \(6, 3\)"),
    ({"plan": np.array([[0, 1, 2], [3, 4, 6]])}, r"actor_chain: plan holds 6 at flat index 5, outside \[0, 6\)"),
    ({"plan": np.zeros((2, 3), np.int32)}, "actor_chain: plan has dtype int32, expected int64"),
    ({"actions": np.array([0, 1, 2, 3, 1, 2])}, r"actor_chain: actions holds 3 at flat index 3, outside \[0, 3\)"),
    ({"record": np.zeros((2, 3), np.float32)[:, ::-1]}, "actor_chain: record is not C-contiguous"),
    ({"kernels": "sse"}, "actor_chain: kernels is 'sse', expected 'auto', 'avx2' or 'portable'"),
])
def test_compiled_chain_refuses_bad_arrays(change: dict[str, Any] | str, message: str) -> None:
    """A wrong array is named before any work starts: the network and its Adam moments stay untouched."""
    arrays = _chain_arrays()
    if change == "exp_avgs":
        arrays["exp_avgs"][2] = np.zeros((8, 7), np.float32)
    else:
        arrays.update(change)
    before = [p.copy() for p in arrays["params"]] + [m.copy() for m in arrays["exp_avgs"] if m.shape != (8, 7)]
    with pytest.raises(ValueError, match=message):
        _ppo.actor_chain(**arrays)
    after = arrays["params"] + [m for m in arrays["exp_avgs"] if m.shape != (8, 7)]
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    critic = _chain_arrays(np.float64)
    critic["params"][4], critic["params"][5] = critic["params"][4][:1], critic["params"][5][:1]
    with pytest.raises(ValueError, match=r"critic_chain: exp_avgs\[4\] \(layer 3 weight\) has shape \(3, 8\), "
                                         r"expected \(1, 8\)"):
        _ppo.critic_chain(**{k: critic[k] for k in ("params", "exp_avgs", "exp_avg_sqs", "adam_steps", "lr", "beta1",
                                                    "beta2", "eps", "inputs", "plan", "record")},
                          returns=np.zeros(6), vf_coef=0.5)


def test_compiled_stub_matches_the_module() -> None:
    """_ppo.pyi declares exactly the module's functions, with the compiled signatures' parameter names."""
    stub = Path(__file__).resolve().parents[1] / "aope_trainer" / "ppo" / "_ppo.pyi"
    declared = {node.name: [a.arg for a in node.args.args] for node in ast.parse(stub.read_text()).body
                if isinstance(node, ast.FunctionDef)}
    assert set(declared) == {name for name in dir(_ppo) if not name.startswith("_")}
    for name, parameters in declared.items():
        signature = getattr(_ppo, name).__doc__.splitlines()[0]
        assert re.findall(r"(\w+):", signature.partition("(")[2].rpartition(")")[0]) == parameters, name


def test_float32_learner_stays_close_to_the_reference(bags: dict[str, Dataset], dims: Dimensions) -> None:
    # the trainer's own path (float32, two threads): rounding only, amplified by Adam's first steps at most to a few
    # lr-sized steps on weights whose gradients are rounding noise
    config = make_config("cdsc", "tiny")
    fast, reference = Learner("cdsc", dims, config, seed=2), Learner("cdsc", dims, config, seed=2)
    got, expected = fast.update(bags["two"]), reference.update(bags["two"], reference=True)
    _assert_same_diagnostics(got, expected, rtol=1e-3)
    for key, state in fast.actor_state_dicts().items():
        for name, tensor in state.items():
            np.testing.assert_allclose(tensor, reference.actor_state_dicts()[key][name], rtol=0, atol=1e-5)
    for key, state in fast.critic_state_dicts().items():
        for name, tensor in state.items():
            np.testing.assert_allclose(tensor, reference.critic_state_dicts()[key][name], rtol=0,
                                       atol=2 * config.lr_critic)


@pytest.mark.parametrize("framework", ["cdsc", "ilgr", "cdic"])
def test_critic_loss_falls_on_fixed_data(bags: dict[str, Dataset], dims: Dimensions, framework: str) -> None:
    learner = Learner(framework, dims, make_config(framework, "tiny"), seed=1)
    key = "critic_loss" if framework == "cdsc" else "PR1_critic_loss"
    losses = [learner.update(bags["two"])[key] for _ in range(4)]
    assert losses[-1] < 0.8 * losses[0], losses
    assert learner.iteration == 4


def test_diagnostic_keys(bags: dict[str, Dataset], dims: Dimensions) -> None:
    per_agent = {f"{a.name}_{k}" for a in AgentId for k in ("actor_loss", "clip_frac", "approx_kl",
                                                           "explained_variance")}
    cdsc = Learner("cdsc", dims, make_config("cdsc", "tiny"), seed=1).update(bags["one"])
    assert set(cdsc) == per_agent | {"critic_loss", "critic_explained_variance", "transitions"}
    ilgr = Learner("ilgr", dims, make_config("ilgr", "tiny"), seed=1).update(bags["one"])
    assert set(ilgr) == per_agent | {f"{a.name}_critic_loss" for a in AgentId} | {"transitions"}
    assert cdsc["transitions"] == bags["one"].n_transitions


def test_resume_continues_bit_for_bit(bags: dict[str, Dataset], dims: Dimensions, tmp_path: Path) -> None:
    config = replace(make_config("cdsc", "tiny"), lr_decay_every=1)  # the schedule moves between updates
    uninterrupted = Learner("cdsc", dims, config, seed=7)
    first = Learner("cdsc", dims, config, seed=7)
    expected = [uninterrupted.update(bags["two"]) for _ in range(3)]
    assert first.update(bags["two"]) == expected[0]
    torch.save(first.state_dict(), tmp_path / "learner.pt")
    resumed = Learner("cdsc", dims, config, seed=99)  # different initial weights and shuffles, all overwritten
    resumed.load_state_dict(torch.load(tmp_path / "learner.pt", weights_only=True))
    assert [resumed.update(bags["two"]) for _ in range(2)] == expected[1:]
    for kind in ("actor_state_dicts", "critic_state_dicts"):
        for key, state in getattr(resumed, kind)().items():
            for name, tensor in state.items():
                assert torch.equal(tensor, getattr(uninterrupted, kind)()[key][name]), (kind, key, name)
    assert resumed.nets.actor_optimizers[AgentId.PC].param_groups[0]["lr"] == pytest.approx(3e-4 * 0.8**2)


def test_state_dicts_are_the_authors_layout(dims: Dimensions) -> None:
    learner = Learner("illr", dims, make_config("illr", "tiny"), seed=1)
    actors, critics = learner.actor_state_dicts(), learner.critic_state_dicts()
    assert list(actors[AgentId.FR]) == [f"actor.{i}.{p}" for i in (0, 2, 4) for p in ("weight", "bias")]
    assert actors[AgentId.PR2]["actor.4.weight"].shape == (4, 128)
    assert actors[AgentId.PC]["actor.0.weight"].dtype == torch.float32
    assert list(critics) == [a.name for a in AgentId]
    assert critics["PR2"]["critic.0.weight"].shape == (128, dims.actor_input[AgentId.PR2])
    shared = Learner("cdsc-mc", dims, make_config("cdsc-mc", "tiny"), seed=1).critic_state_dicts()
    assert list(shared) == ["shared"] and shared["shared"]["critic.0.weight"].shape == (128, dims.global_state)
    # init (§16.1): orthogonal rows scaled by the gain, zero biases
    w = actors[AgentId.PR2]["actor.4.weight"]
    np.testing.assert_allclose(w @ w.T, 0.01**2 * torch.eye(4), atol=1e-7)
    assert not actors[AgentId.FR]["actor.0.bias"].any()
    other = Learner("illr", dims, make_config("illr", "tiny"), seed=2)
    other.load_weights(actors, critics)
    assert torch.equal(other.actor_state_dicts()[AgentId.PR1]["actor.2.weight"], actors[AgentId.PR1]["actor.2.weight"])


def test_data_of_another_order_set_is_refused(bags: dict[str, Dataset], hm: OrderSet) -> None:
    learner = Learner("cdsc", Dimensions(hm), make_config("cdsc", "tiny"), seed=1)
    with pytest.raises(ValueError, match=r"FR transitions have .* sizes \(50, 42, 242\), the learner's networks \(49,"):
        learner.update(bags["one"])


def test_presets_and_config_checks() -> None:
    assert make_config("cdsc-mc").lam == 1.0 and make_config("cdsc", lam=0.5).lam == 0.5
    assert make_config("illr") == PPOConfig()
    differences = dict((field, (paper, tiny)) for field, paper, tiny in preset_differences("tiny"))
    assert differences["episodes_per_iteration"] == (64, 4) and differences["epochs"] == (5, 1)
    assert "lr_actor" not in differences and preset_differences("paper") == []
    assert PPOConfig().lr_factor(249) == 1.0 and PPOConfig().lr_factor(500) == pytest.approx(0.64)
    assert PPOConfig.from_dict(PPOConfig().to_dict()) == PPOConfig()
    with pytest.raises(ValueError, match="cdsc-mc fixes lam = 1.0"):
        make_config("cdsc-mc", lam=0.5)
    with pytest.raises(ValueError, match="lam applies to cdsc only"):
        make_config("ilgr", lam=0.5)
    with pytest.raises(ValueError, match="unknown framework 'ppo'"):
        make_config("ppo")
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        make_config("cdsc", "huge")
    with pytest.raises(ValueError, match=r"PPOConfig.minibatch must be an integer >= 1, got 0"):
        PPOConfig(minibatch=0)
    with pytest.raises(ValueError, match=r"PPOConfig.clip must be in \(0, 1\), got 1.5"):
        PPOConfig(clip=1.5)
    with pytest.raises(ValueError, match="unknown field"):
        PPOConfig.from_dict({"clip_eps": 0.2})

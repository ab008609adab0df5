"""Inference of the §16.1 actor with the §16.2 masked distribution (aope_agents.learned.mlp and LearnedPolicy):
the same bits for every batch size and thread count, log-probabilities as PyTorch computes them from the same
float32 weights, sampling keyed by (seed, agent, k) on its own stream, greedy = argmax of q."""

from __future__ import annotations

import hashlib
import os
import pickle
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from learned_support import Actor, make_checkpoint, random_networks

from aope_agents.learned.mlp import SAMPLING_STREAM, MaskedActor
from aope_agents.policies.errors import NoValidActionError, PolicySpecError
from aope_agents.policies.policy import PolicyBatch, PolicyRequest
from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AgentId
from aope_sim_node.sim.counter_rng import counter_hash, uniform01
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import VecSimulator

ROOT = Path(__file__).resolve().parents[1]


def sharp_actor(n_in: int, n_actions: int, seed: int) -> Actor:
    """A §16.1 actor with large output weights and biases, so that π is far from uniform."""
    actor = Actor(n_in, n_actions, torch.Generator().manual_seed(seed))
    generator = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        actor.actor[4].weight.normal_(0.0, 0.15, generator=generator)
        actor.actor[0].bias.normal_(0.0, 0.5, generator=generator)
        actor.actor[4].bias.normal_(0.0, 1.0, generator=generator)
    return actor


def inputs(n_rows: int, n_in: int, n_actions: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 1.0, (n_rows, n_in))
    masks = (rng.random((n_rows, n_actions)) < 0.5).astype(np.int8)
    masks[np.arange(n_rows), rng.integers(0, n_actions, n_rows)] = 1
    return x, masks


def test_forward_is_bitwise_batch_invariant() -> None:
    for n_in, n_actions in ((124, 4), (50, 42), (45, 16), (31, 3), (124, 95)):
        actor = MaskedActor(sharp_actor(n_in, n_actions, n_in).state_dict())
        x, masks = inputs(40, n_in, n_actions, n_actions)
        full = actor.logits(x)
        single = np.concatenate([actor.logits(x[i : i + 1]) for i in range(len(x))])
        assert single.tobytes() == full.tobytes()
        for size in range(1, len(x) + 1):
            assert actor.logits(x[:size]).tobytes() == full[:size].tobytes(), size
        seeds, ks = np.arange(40, dtype=np.int64) + 7, np.arange(40, dtype=np.int64) * 5
        actions, log_probs = actor.act(x, masks, seeds, 2, ks, greedy=False)
        for i in range(len(x)):
            one = actor.act(x[i : i + 1], masks[i : i + 1], seeds[i : i + 1], 2, ks[i : i + 1], greedy=False)
            assert (one[0][0], one[1][0].tobytes()) == (actions[i], log_probs[i].tobytes())


def test_forward_is_bitwise_thread_invariant(tmp_path: Path) -> None:
    """Two Python threads at once (the core releases the GIL), and 1 vs 2 BLAS/OpenMP threads in fresh processes
    (reading the same weights and inputs from a file)."""
    state_dict = {key: value.numpy() for key, value in sharp_actor(124, 4, 3).state_dict().items()}
    x, _ = inputs(16, 124, 4, 1)
    np.savez(tmp_path / "case.npz", x=x, **state_dict)
    actor = MaskedActor(state_dict)
    reference = actor.logits(x).tobytes()
    results: list[bytes] = []
    workers = [threading.Thread(target=lambda: results.extend(actor.logits(x).tobytes() for _ in range(200)))
               for _ in range(2)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    assert set(results) == {reference}
    script = ("import hashlib, sys, numpy as np; from aope_agents.learned.mlp import MaskedActor;"
              "case = dict(np.load(sys.argv[1])); x = case.pop('x');"
              "print(hashlib.sha256(MaskedActor(case).logits(x).tobytes()).hexdigest())")
    digests = set()
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads,
               "PYTHONPATH": str(ROOT)}
        digests.add(subprocess.run([sys.executable, "-c", script, str(tmp_path / "case.npz")], env=env, cwd=ROOT,
                                   capture_output=True, text=True, check=True).stdout.strip())
    assert digests == {hashlib.sha256(reference).hexdigest()}


def test_log_probs_match_torch() -> None:
    """log π̂(a) against PyTorch's float32 network and Categorical over q = softmax ⊙ mask (as at update time)."""
    for n_in, n_actions in ((124, 4), (50, 42), (31, 3)):
        module = sharp_actor(n_in, n_actions, 11)
        actor = MaskedActor(module.state_dict())
        x, masks = inputs(200, n_in, n_actions, 5)
        actions, log_probs = actor.act(x, masks, np.arange(200), 1, np.arange(200), greedy=False)
        with torch.no_grad():
            probs = module.actor(torch.from_numpy(x).float()) * torch.from_numpy(masks).float()
            expected = torch.distributions.Categorical(probs=probs).log_prob(torch.from_numpy(actions))
            logits = module.actor[:5](torch.from_numpy(x).float())
        assert np.all(masks[np.arange(200), actions] == 1)
        # both are float32 networks, each ~1e-6 from the float64 value of the same weights
        np.testing.assert_allclose(log_probs, expected.double().numpy(), rtol=0, atol=3e-6)
        np.testing.assert_allclose(actor.logits(x), logits.numpy(), rtol=0, atol=1e-5)
        assert np.ptp(log_probs) > 1.0  # the distributions are far from uniform: the check has teeth


def test_sampling_is_the_inverse_cdf_of_the_keyed_uniform() -> None:
    module = sharp_actor(50, 42, 2)
    actor = MaskedActor(module.state_dict())
    x, masks = inputs(300, 50, 42, 9)
    seeds, ks = np.full(300, 123, np.int64), np.arange(300, dtype=np.int64)
    actions, _ = actor.act(x, masks, seeds, 0, ks, greedy=False)
    z = actor.logits(x).astype(np.float64)
    p = np.exp(z - z.max(axis=1, keepdims=True))
    q = p / p.sum(axis=1, keepdims=True) * masks
    pi = q / q.sum(axis=1, keepdims=True)
    for row in range(300):
        u = uniform01(counter_hash(123, 0, row, SAMPLING_STREAM))
        assert actions[row] == int(np.argmax(np.cumsum(pi[row]) > u))
    # another stream (random:N's) or another key gives other draws
    assert not np.array_equal(actions, actor.act(x, masks, seeds + 1, 0, ks, greedy=False)[0])
    assert not np.array_equal(actions, actor.act(x, masks, seeds, 1, ks, greedy=False)[0])
    greedy, greedy_log_probs = actor.act(x, masks, seeds, 0, ks, greedy=True)
    assert np.array_equal(greedy, np.argmax(q, axis=1)) and not greedy_log_probs.any()


def test_learned_policy_batch_equals_act_and_survives_pickling(tmp_path: Path) -> None:
    lm = load_orders("LM")
    make_checkpoint(tmp_path / "ckpt", lm, output_gain=1.0)
    for spec in (f"ckpt:{tmp_path / 'ckpt'}", f"ckpt:{tmp_path / 'ckpt'}:greedy"):
        joint = resolve(spec, lm)
        copy = pickle.loads(pickle.dumps(joint))
        vec = VecSimulator(lm, 8)
        vec.reset(np.arange(8) + 3)
        inputs_ = vec.actor_inputs()
        for agent in AgentId:
            n_in, n_actions = vec.dims.actor_input[agent], vec.dims.n_actions[agent]
            rng = np.random.default_rng(int(agent))
            masks = (rng.random((8, n_actions)) < 0.5).astype(np.int8)
            masks[:, 0] = 1
            x = inputs_[:, :n_in] + rng.normal(size=(8, n_in))
            batch = PolicyBatch(agent, np.arange(8, dtype=np.int64), np.arange(8, dtype=np.int64) + 10, masks, x)
            actions, log_probs = joint[agent].act_batch(batch)
            assert [copy[agent].act(PolicyRequest(i, 10 + i, agent, -1, 0, masks[i], x[i])) for i in range(8)] == \
                list(zip(actions.tolist(), log_probs.tolist()))
        assert joint[AgentId.FR].policy_id.startswith("cdsc:LM@") and joint.name == copy.name
        assert joint[AgentId.PR2].policy_id.endswith(":greedy") == spec.endswith(":greedy")


def test_learned_policy_errors(tmp_path: Path) -> None:
    lm = load_orders("LM")
    make_checkpoint(tmp_path / "ckpt", lm)
    joint = resolve(f"ckpt:{tmp_path / 'ckpt'}", lm)
    mask = np.zeros(42, np.int8)
    with pytest.raises(NoValidActionError, match=r"cdsc:LM@.*no valid action in batch row 0 \(k=5\)"):
        joint[AgentId.FR].act(PolicyRequest(1, 5, AgentId.FR, -1, 0, mask, np.zeros(50)))
    with pytest.raises(PolicySpecError, match="actor of FR, asked to decide for PC"):
        joint[AgentId.FR].act(PolicyRequest(1, 5, AgentId.PC, 0, 0, np.ones(16, np.int8), np.zeros(45)))
    with pytest.raises(ValueError, match=r"x must have shape \[rows, 50\]"):
        joint[AgentId.FR].act(PolicyRequest(1, 5, AgentId.FR, -1, 0, np.ones(42, np.int8), np.zeros(49)))


def test_networks_are_seeded() -> None:
    lm = load_orders("LM")
    first, second = random_networks(lm, "cdsc", 4)[0], random_networks(lm, "cdsc", 4)[0]
    assert all(torch.equal(first["PC"].state_dict()[key], value) for key, value in second["PC"].state_dict().items())

"""The §16.5 PPO update, twice: a plain per-network reference and the fast compiled implementation the trainer uses.

Both take the same networks (torch modules with their torch.optim.Adam), the same prepared data and the same
minibatch plan (drawn once from the learner's seeded generator by draw_plan), and give the same parameters, Adam
state and diagnostics (tests/test_ppo_update.py: to 1e-5 in float64; in float32, Adam's first steps, ≈ lr·sign(g),
turn the rounding noise of near-zero gradients into differences of up to ~1e-4 on a few weights).

  ILLR, ILGR, CDIC  per agent, `epochs` epochs; in each minibatch a critic step, then an actor step
  CDSC              the shared critic for `critic_epochs` epochs, then each actor for `epochs` epochs
  actor loss        −mean(min(ρA, clip(ρ, 1 ± ε)A)) − ent_coef · entropy, ρ = exp(log π̂_new(a) − log π̂_old(a)),
                    π̂ the masked, renormalised policy of the stored mask (§16.2); no advantage normalisation
  critic loss       vf_coef · MSE(V, C); Adam per network, no gradient clipping, no value clipping

Minibatch plan (draw order of the shuffles): CDSC: the critic's epochs, then FR, PC, PR1, PR2, `epochs` each;
otherwise FR, PC, PR1, PR2, `epochs` each, one shuffle shared by the agent's critic and actor.

The fast implementation: every network's updates form an independent chain (the advantages and returns are fixed
at collection, and each network has its own Adam), so each chain runs whole in one compiled call (_ppo, built
from aope_trainer/ppo/src): per step of the plan it gathers the minibatch's rows, runs the forward pass, the loss's
gradient, the backward pass (no input gradient for layer 1) and torch.optim.Adam's step, in place on the numpy
views of the module's tensors and of the optimizer's exp_avg/exp_avg_sq (state created as torch creates it;
state["step"] advanced after the chain). Each network keeps its own shapes: no padding. The products run in
register-blocked AVX2+FMA microkernels where the CPU has them (a portable build otherwise, or with
kernels="portable"; the tests run both), float32 or float64 after the networks' dtype. The calls release the GIL:
with threads=2 the chains, longest first (network_flops), go to two threads as each gets free (for CDSC the shared
critic on one, the four actors on the other).
Diagnostics (stable keys): <AGENT>_actor_loss (mean over minibatches of the clipped surrogate, entropy left out),
<AGENT>_clip_frac (last minibatch: |ρ − 1| > ε), <AGENT>_approx_kl (mean((ρ − 1) − log ρ): mean over minibatches
for CDSC and CDIC, last minibatch for ILLR and ILGR), and per critic its loss (mean over minibatches) and explained
variance (last minibatch): critic_loss and critic_explained_variance for CDSC, else <AGENT>_critic_loss and
<AGENT>_explained_variance.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from torch import nn

from aope_agents.learned.frameworks import SHARED_CRITIC, Framework
from aope_interfaces_py.agents import AgentId
from aope_trainer.ppo.config import PPOConfig
from aope_trainer.ppo.maths import explained_variance, minibatch_indices
from aope_trainer.ppo import _ppo
from aope_trainer.ppo.networks import Actor, Critic, masked_log_prob

__all__ = [
    "ActorData",
    "CriticData",
    "Networks",
    "Plan",
    "UpdateData",
    "critic_values",
    "draw_plan",
    "fast_update",
    "network_flops",
    "plan_flops",
    "reference_update",
    "single_threaded_torch",
]

@dataclass(frozen=True)
class _NetworkData:
    """What one network's minibatches are drawn from: a row of every array per transition."""

    inputs: np.ndarray
    """[n, the network's input size]"""

    def __len__(self) -> int:
        return len(self.inputs)


@dataclass(frozen=True)
class ActorData(_NetworkData):
    """One agent's transitions for its actor (inputs: its actor inputs), float32 / int64."""

    masks: np.ndarray
    """[n, n_actions], 1 = valid"""
    actions: np.ndarray
    old_log_probs: np.ndarray
    """the collecting policy's log π̂(a)"""
    advantages: np.ndarray
    """scaled as §15.4 says"""


@dataclass(frozen=True)
class CriticData(_NetworkData):
    """One critic's inputs and targets C, float32."""

    returns: np.ndarray


@dataclass(frozen=True)
class UpdateData:
    framework: Framework
    actors: dict[AgentId, ActorData]
    critics: dict[str, CriticData]
    """SHARED_CRITIC (CDSC) or the agent names"""


@dataclass
class Networks:
    """The trained modules and their Adam optimisers (the learner's state)."""

    actors: dict[AgentId, Actor]
    critics: dict[str, Critic]
    actor_optimizers: dict[AgentId, torch.optim.Adam]
    critic_optimizers: dict[str, torch.optim.Adam]


@dataclass(frozen=True)
class Plan:
    """Every minibatch of one update, [steps, batch] row indices per network, all epochs in order."""

    actors: dict[AgentId, np.ndarray]
    critics: dict[str, np.ndarray]


def _epochs(n: int, epochs: int, size: int, rng: np.random.Generator) -> np.ndarray:
    batches = [batch for _ in range(epochs) for batch in minibatch_indices(n, size, rng)]
    return np.stack(batches) if batches else np.zeros((0, 0), np.int64)


def draw_plan(data: UpdateData, config: PPOConfig, rng: np.random.Generator) -> Plan:
    """The update's minibatches, shuffled in the documented order (module docstring)."""
    if data.framework.shared_critic:
        critics = {SHARED_CRITIC: _epochs(len(data.critics[SHARED_CRITIC]), config.critic_epochs, config.minibatch,
                                          rng)}
        actors = {agent: _epochs(len(d), config.epochs, config.minibatch, rng) for agent, d in data.actors.items()}
        return Plan(actors, critics)
    actors = {agent: _epochs(len(d), config.epochs, config.minibatch, rng) for agent, d in data.actors.items()}
    return Plan(actors, {agent.name: actors[agent] for agent in actors})


# ---------------------------------------------------------------------------------------------------- diagnostics


def _diagnostics(data: UpdateData, plan: Plan, config: PPOConfig, ratios: dict[AgentId, np.ndarray],
                 values: dict[str, np.ndarray]) -> dict[str, float]:
    """The stable diagnostics of per-step ratios ([steps, batch] per actor) and critic values before each step."""
    out: dict[str, float] = {}
    for agent, ratio in ratios.items():
        if ratio.size == 0:
            continue
        advantages = data.actors[agent].advantages[plan.actors[agent]].astype(np.float64)
        ratio = ratio.astype(np.float64)
        surrogate = np.minimum(ratio * advantages, np.clip(ratio, 1 - config.clip, 1 + config.clip) * advantages)
        kl = ((ratio - 1) - np.log(ratio)).mean(axis=1)
        out[f"{agent.name}_actor_loss"] = float(-surrogate.mean(axis=1).mean())
        out[f"{agent.name}_clip_frac"] = float((np.abs(ratio[-1] - 1) > config.clip).mean())
        out[f"{agent.name}_approx_kl"] = float(kl.mean() if data.framework.kl_over_minibatches else kl[-1])
    for key, value in values.items():
        if value.size == 0:
            continue
        returns = data.critics[key].returns[plan.critics[key]].astype(np.float64)
        loss = config.vf_coef * ((value.astype(np.float64) - returns) ** 2).mean(axis=1)
        prefix = "critic" if key == SHARED_CRITIC else f"{key}_critic"
        out[f"{prefix}_loss"] = float(loss.mean())
        out["critic_explained_variance" if key == SHARED_CRITIC else f"{key}_explained_variance"] = explained_variance(
            returns[-1], value[-1])
    return out


# ------------------------------------------------------------------------------------------------------ reference


def _actor_step(actor: Actor, optimizer: torch.optim.Adam, data: ActorData, batch: np.ndarray, config: PPOConfig
                ) -> np.ndarray:
    x = torch.from_numpy(data.inputs[batch])
    log_prob, entropy = masked_log_prob(actor(x), torch.from_numpy(data.masks[batch]),
                                        torch.from_numpy(data.actions[batch]))
    ratio = torch.exp(log_prob - torch.from_numpy(data.old_log_probs[batch]))
    advantages = torch.from_numpy(data.advantages[batch])
    surrogate = torch.min(ratio * advantages, torch.clamp(ratio, 1 - config.clip, 1 + config.clip) * advantages)
    loss = -surrogate.mean() - config.ent_coef * entropy.mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return ratio.detach().numpy()


def _critic_step(critic: Critic, optimizer: torch.optim.Adam, data: CriticData, batch: np.ndarray,
                 config: PPOConfig) -> np.ndarray:
    value = critic(torch.from_numpy(data.inputs[batch])).squeeze(-1)
    loss = config.vf_coef * nn.functional.mse_loss(value, torch.from_numpy(data.returns[batch]))
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return value.detach().numpy()


@contextmanager
def single_threaded_torch() -> Iterator[None]:
    """torch on one intra-op thread for a while: its thread pool costs more than it gives on these small tensors
    (and far more when other processes load the cores)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def reference_update(nets: Networks, data: UpdateData, plan: Plan, config: PPOConfig) -> dict[str, float]:
    """§16.5 as written: one network and one minibatch after another, torch autograd and torch.optim.Adam."""
    with single_threaded_torch():
        return _reference_update(nets, data, plan, config)


def _reference_update(nets: Networks, data: UpdateData, plan: Plan, config: PPOConfig) -> dict[str, float]:
    ratios: dict[AgentId, list[np.ndarray]] = {agent: [] for agent in data.actors}
    values: dict[str, list[np.ndarray]] = {key: [] for key in data.critics}
    if data.framework.shared_critic:
        for batch in plan.critics[SHARED_CRITIC]:
            values[SHARED_CRITIC].append(_critic_step(nets.critics[SHARED_CRITIC],
                                                      nets.critic_optimizers[SHARED_CRITIC],
                                                      data.critics[SHARED_CRITIC], batch, config))
        for agent, actor_data in data.actors.items():
            for batch in plan.actors[agent]:
                ratios[agent].append(_actor_step(nets.actors[agent], nets.actor_optimizers[agent], actor_data, batch,
                                                 config))
    else:
        for agent, actor_data in data.actors.items():
            for batch in plan.actors[agent]:
                values[agent.name].append(_critic_step(nets.critics[agent.name], nets.critic_optimizers[agent.name],
                                                       data.critics[agent.name], batch, config))
                ratios[agent].append(_actor_step(nets.actors[agent], nets.actor_optimizers[agent], actor_data, batch,
                                                 config))
    return _diagnostics(data, plan, config, {a: np.array(r) for a, r in ratios.items()},
                        {k: np.array(v) for k, v in values.items()})


# ----------------------------------------------------------------------------------------------------------- fast


def network_flops(inputs: int, hidden: int, outputs: int, steps: int, batch: int) -> int:
    """Multiply-add flops (2 per product term) of `steps` minibatch steps of one network: the forward pass, the
    weight gradients and the input gradients of layers 2 and 3 (layer 1 needs none); biases, activations, losses
    and Adam are not counted."""
    layers = inputs * hidden + hidden * hidden + hidden * outputs
    return 2 * steps * batch * (2 * layers + hidden * hidden + hidden * outputs)


def plan_flops(data: UpdateData, plan: Plan, hidden: int) -> int:
    """The update's flops (network_flops summed over every network of the plan)."""
    chains = [(d.inputs.shape[1], d.masks.shape[1], plan.actors[a]) for a, d in data.actors.items()]
    chains += [(d.inputs.shape[1], 1, plan.critics[k]) for k, d in data.critics.items()]
    return sum(network_flops(i, hidden, o, *p.shape) for i, o, p in chains if p.size)


class _Chain:
    """One network's steps for the compiled chain: its tensors and Adam moments as numpy views (the compiled code
    updates them in place), with Adam's state created as torch.optim.Adam creates it on its first step."""

    def __init__(self, module: nn.Module, optimizer: torch.optim.Adam, inputs: np.ndarray, outputs: int,
                 batches: np.ndarray, hidden: int) -> None:
        group = optimizer.param_groups[0]
        if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
            raise ValueError("the compiled update implements Adam without weight decay, amsgrad or maximize")
        parameters = list(module.parameters())
        for parameter in parameters:
            if parameter not in optimizer.state:
                optimizer.state[parameter] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(parameter),
                                              "exp_avg_sq": torch.zeros_like(parameter)}
        self.states = [optimizer.state[parameter] for parameter in parameters]
        beta1, beta2 = group["betas"]
        self.args = ([p.detach().numpy() for p in parameters], [s["exp_avg"].numpy() for s in self.states],
                     [s["exp_avg_sq"].numpy() for s in self.states], int(self.states[0]["step"].item()),
                     float(group["lr"]), float(beta1), float(beta2), float(group["eps"]), inputs,
                     np.ascontiguousarray(batches, np.int64))
        self.steps = len(batches)
        self.record = np.empty(batches.shape, inputs.dtype)
        self.flops = network_flops(inputs.shape[1], hidden, outputs, *batches.shape)

    def finish(self) -> None:
        for state in self.states:
            state["step"] += self.steps


# one function per kind, so that a profile's Python stacks (py-spy) tell the critics' chains from the actors'
def _actor_chain(chain: _Chain, d: ActorData, config: PPOConfig, kernels: str) -> None:
    _ppo.actor_chain(*chain.args, d.masks, d.actions, d.old_log_probs, d.advantages, config.clip, config.ent_coef,
                     chain.record, kernels)


def _critic_chain(chain: _Chain, c: CriticData, config: PPOConfig, kernels: str) -> None:
    _ppo.critic_chain(*chain.args, c.returns, config.vf_coef, chain.record, kernels)


def critic_values(critic: Critic, inputs: np.ndarray, threads: int = 2, kernels: str = "auto") -> np.ndarray:
    """V of every row of inputs (the critic's dtype) by the compiled forward pass, the rows split between `threads`
    threads (each row's value depends on that row alone: the same bits for any split)."""
    params = [p.detach().numpy() for p in critic.parameters()]
    values = np.empty(len(inputs), inputs.dtype)
    bounds = np.linspace(0, len(inputs), max(threads, 1) + 1).astype(int)
    parts = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    with ThreadPoolExecutor(len(parts) or 1) as pool:  # each call releases the GIL
        list(pool.map(lambda part: _ppo.critic_values(params, inputs[part], values[part], kernels), parts))
    return values


def fast_update(nets: Networks, data: UpdateData, plan: Plan, config: PPOConfig, threads: int = 2,
                kernels: str = "auto") -> dict[str, float]:
    """The same update as reference_update (same numbers up to float rounding), each network's whole chain of
    steps in one compiled call (_ppo); with threads >= 2 the chains run on two threads, the largest first.
    `kernels`: "auto" (AVX2+FMA where the CPU has them), "avx2" or "portable"."""
    calls: list[tuple[_Chain, Callable[[], None]]] = []
    actors: dict[AgentId, _Chain] = {}
    critics: dict[str, _Chain] = {}
    for agent, d in data.actors.items():
        if len(plan.actors[agent]):
            chain = actors[agent] = _Chain(nets.actors[agent], nets.actor_optimizers[agent], d.inputs,
                                           d.masks.shape[1], plan.actors[agent], config.hidden)
            calls.append((chain, partial(_actor_chain, chain, d, config, kernels)))
    for key, c in data.critics.items():
        if len(plan.critics[key]):
            chain = critics[key] = _Chain(nets.critics[key], nets.critic_optimizers[key], c.inputs, 1,
                                          plan.critics[key], config.hidden)
            calls.append((chain, partial(_critic_chain, chain, c, config, kernels)))
    # the chains are independent (the advantages are fixed at collection): longest first onto free threads
    calls.sort(key=lambda call: -call[0].flops)
    if threads >= 2 and len(calls) > 1:
        with ThreadPoolExecutor(2) as pool:  # each call releases the GIL
            list(pool.map(lambda call: call[1](), calls))
    else:
        for _, run in calls:
            run()
    for chain, _ in calls:
        chain.finish()
    return _diagnostics(data, plan, config, {a: c.record for a, c in actors.items()},
                        {k: c.record for k, c in critics.items()})

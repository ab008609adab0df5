"""The §16.5 PPO update, twice: a plain per-network reference and the fast stacked implementation the trainer uses.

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

The fast implementation: the critics' and the actors' updates are independent chains (the advantages are fixed
at collection), so every network of a kind is stacked into [n, P] parameter, gradient and Adam buffers (TorchRL
MultiAgentMLP style: zero-padded inputs, masked-out padded logits, so the maths is exact) and the stacks take one
batched step per loop step, with hand-written forward and backward passes (torch without autograd, preallocated
buffers and views, one gather of packed rows per step, tanh as 2·sigmoid(2x) − 1) and torch's fused Adam kernel
with per-network step counts. Networks that run out of minibatches leave the stack: each stack orders its networks
by their number of steps, so the active ones are always a prefix. The critics' stack and the actors' stack run on
two threads (torch ops release the GIL), each with one intra-op thread.

Diagnostics (stable keys): <AGENT>_actor_loss (mean over minibatches of the clipped surrogate, entropy left out),
<AGENT>_clip_frac (last minibatch: |ρ − 1| > ε), <AGENT>_approx_kl (mean((ρ − 1) − log ρ): mean over minibatches
for CDSC and CDIC, last minibatch for ILLR and ILGR), and per critic its loss (mean over minibatches) and explained
variance (last minibatch): critic_loss and critic_explained_variance for CDSC, else <AGENT>_critic_loss and
<AGENT>_explained_variance.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from aope_agents.learned.frameworks import SHARED_CRITIC, Framework
from aope_interfaces_py.agents import AgentId
from aope_trainer.ppo.config import PPOConfig
from aope_trainer.ppo.maths import explained_variance, minibatch_indices
from aope_trainer.ppo.networks import Actor, Critic, masked_log_prob

__all__ = [
    "ActorData",
    "CriticData",
    "Networks",
    "Plan",
    "UpdateData",
    "draw_plan",
    "fast_update",
    "reference_update",
    "single_threaded_torch",
]

_MASKED_LOGIT = -1e30
"""Added to the logits of invalid (and padded) actions: exp gives exactly 0, and 0 × it stays finite."""
_EXP_FLOOR = -80.0
"""e^−80 ≈ 1.8e-35: below it a probability is rounded to 0 in float32 sums"""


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


class _Stack:
    """n networks of one kind (actors or critics) stacked for batched steps: parameters, gradients and Adam moments
    in [n, P] buffers (each network's layers zero-padded to the largest input and output), the layers as [n, ...]
    views, and the packed per-row training data with every step's gather indices."""

    def __init__(self, modules: list[nn.Sequential], optimizers: list[torch.optim.Adam], widths: list[int],
                 outputs: list[int], plans: list[np.ndarray], config: PPOConfig) -> None:
        self.n = len(modules)
        self.config = config
        self.modules = modules
        self.optimizers = optimizers
        self.widths, self.outputs = widths, outputs
        self.in_max, self.out_max = max(widths), max(outputs)
        hidden = config.hidden
        shapes = [(hidden, self.in_max), (hidden,), (hidden, hidden), (hidden,), (self.out_max, hidden),
                  (self.out_max,)]
        sizes = [int(np.prod(shape)) for shape in shapes]
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        self.dtype = modules[0][0].weight.dtype
        self.param, self.grad, self.exp_avg, self.exp_avg_sq = (
            torch.zeros(self.n, int(offsets[-1]), dtype=self.dtype) for _ in range(4))

        def views(buffer: torch.Tensor) -> list[torch.Tensor]:
            return [buffer[:, a:b].view(self.n, *shape) for a, b, shape in zip(offsets[:-1], offsets[1:], shapes)]

        self.w1, self.b1, self.w2, self.b2, self.w3, self.b3 = views(self.param)
        self.gw1, self.gb1, self.gw2, self.gb2, self.gw3, self.gb3 = views(self.grad)
        self._views = views
        self.steps = np.zeros(self.n, np.int64)
        self._load()
        self.batch = max((plan.shape[1] for plan in plans), default=0)
        self.n_steps = np.array([len(plan) for plan in plans])
        self.max_steps = int(self.n_steps.max(initial=0))
        # active networks at step s: those with more than s steps, a prefix because the caller sorts them
        self.active = (self.n_steps[None, :] > np.arange(self.max_steps)[:, None]).sum(axis=1)
        rates = {optimizer.param_groups[0]["lr"] for optimizer in optimizers}
        if len(rates) != 1:
            raise ValueError(f"stacked networks need one learning rate, got {sorted(rates)}")
        self.lr = float(rates.pop())
        # Adam step counts: one float32 tensor (one add per step), 0-d views for the fused kernel
        self.step_count = torch.tensor(self.steps, dtype=torch.float32)
        self.step_counts = list(self.step_count.unbind(0))
        self.param_rows, self.grad_rows, self.exp_avg_rows, self.exp_avg_sq_rows = (
            list(buffer.unbind(0)) for buffer in (self.param, self.grad, self.exp_avg, self.exp_avg_sq))
        batch = max(self.batch, 1)
        self.h1 = torch.empty(self.n, batch, hidden, dtype=self.dtype)
        self.h2 = torch.empty(self.n, batch, hidden, dtype=self.dtype)
        self.dh1 = torch.empty(self.n, batch, hidden, dtype=self.dtype)
        self.dh2 = torch.empty(self.n, batch, hidden, dtype=self.dtype)
        self.tmp1 = torch.empty(self.n, batch, hidden, dtype=self.dtype)
        self.tmp2 = torch.empty(self.n, batch, hidden, dtype=self.dtype)
        self.z3 = torch.empty(self.n, batch, self.out_max, dtype=self.dtype)
        self.dz3 = torch.empty(self.n, batch, self.out_max, dtype=self.dtype)

    def _linears(self, i: int) -> list[nn.Linear]:
        return [layer for layer in self.modules[i] if isinstance(layer, nn.Linear)]

    def _tensor_slots(self, i: int) -> list[tuple[torch.Tensor, tuple[slice, ...], int]]:
        """(module tensor, its region in the padded layout, index of the layout view) of network i."""
        regions = [(slice(None), slice(0, self.widths[i])), (slice(None),), (slice(None), slice(None)),
                   (slice(None),), (slice(0, self.outputs[i]), slice(None)), (slice(0, self.outputs[i]),)]
        tensors = [t for layer in self._linears(i) for t in (layer.weight, layer.bias)]
        return list(zip(tensors, regions, range(len(regions))))

    def _load(self) -> None:
        """Parameters and Adam state of the modules into the buffers."""
        buffers = (self.param, self.exp_avg, self.exp_avg_sq)
        layouts = [self._views(buffer) for buffer in buffers]
        for i in range(self.n):
            state = self.optimizers[i].state
            for tensor, region, index in self._tensor_slots(i):
                layouts[0][index][i][region].copy_(tensor.detach())
                if tensor in state:
                    layouts[1][index][i][region].copy_(state[tensor]["exp_avg"])
                    layouts[2][index][i][region].copy_(state[tensor]["exp_avg_sq"])
                    self.steps[i] = int(state[tensor]["step"].item())

    def store(self) -> None:
        """Parameters and Adam state back into the modules and optimizers (state created as torch's Adam does)."""
        layouts = [self._views(buffer) for buffer in (self.param, self.exp_avg, self.exp_avg_sq)]
        for i in range(self.n):
            state = self.optimizers[i].state
            for tensor, region, index in self._tensor_slots(i):
                with torch.no_grad():
                    tensor.copy_(layouts[0][index][i][region])
                steps = float(self.step_counts[i].item())
                if steps == 0:
                    continue
                entry = state.setdefault(tensor, {})
                entry["step"] = torch.tensor(steps)
                entry["exp_avg"] = layouts[1][index][i][region].clone()
                entry["exp_avg_sq"] = layouts[2][index][i][region].clone()

    def pack(self, widths: list[int], columns: list[list[np.ndarray | float]], plans: list[np.ndarray]) -> None:
        """Packed rows and the gather indices of every step: network i's columns side by side, part j in `widths[j]`
        columns (an array narrower than that is zero-padded, a float fills its column), one zero row at the end
        for padded batch slots."""
        self.part_widths = widths
        bounds = np.concatenate([[0], np.cumsum(widths)])
        sizes = [len(parts[0]) for parts in columns]  # type: ignore[arg-type]
        rows = np.zeros((sum(sizes) + 1, bounds[-1]), torch.empty(0, dtype=self.dtype).numpy().dtype)
        starts = np.concatenate([[0], np.cumsum(sizes)])
        for i, parts in enumerate(columns):
            for j, part in enumerate(parts):
                target = rows[starts[i] : starts[i + 1], bounds[j] : bounds[j + 1]]
                if isinstance(part, np.ndarray):
                    target[:, : part.shape[1] if part.ndim == 2 else 1] = part.reshape(len(target), -1)
                else:
                    target[:] = part
        self.rows = torch.from_numpy(rows)
        self.row_buffer = torch.empty(self.n * max(self.batch, 1), int(bounds[-1]), dtype=self.dtype)
        pad = sum(sizes)
        index = np.full((self.max_steps, self.n, max(self.batch, 1)), pad, np.int64)
        for i, plan in enumerate(plans):
            index[: len(plan), i, : plan.shape[1] if plan.size else 0] = plan + starts[i]
        self.index = torch.from_numpy(index.reshape(self.max_steps, -1))
        self._prefixes: dict[int, _Prefix] = {}

    def prefix(self, s: int) -> _Prefix:
        """Step s's gathered rows, in the views of its active networks (built once per prefix length)."""
        m = int(self.active[s])
        if m not in self._prefixes:
            self._prefixes[m] = _Prefix(self, m)
        view = self._prefixes[m]
        torch.index_select(self.rows, 0, self.index[s, : view.size], out=view.rows)
        return view

    def hidden(self, v: _Prefix) -> None:
        _tanh(torch.baddbmm(v.b1, v.x, v.w1t, beta=2, alpha=2, out=v.h1))
        _tanh(torch.baddbmm(v.b2, v.h1, v.w2t, beta=2, alpha=2, out=v.h2))

    def backward(self, v: _Prefix) -> None:
        """Gradients of all layers into self.grad, from the output layer's gradient in v.dz3 [m, batch, out]."""
        torch.bmm(v.dz3t, v.h2, out=v.gw3)
        torch.sum(v.dz3, 1, out=v.gb3)
        dz2 = torch.bmm(v.dz3, v.w3, out=v.dh2)
        dz2.sub_(torch.mul(v.h2, v.h2, out=v.tmp2).mul_(dz2))  # tanh' = 1 − h²
        torch.bmm(v.dh2t, v.h1, out=v.gw2)
        torch.sum(dz2, 1, out=v.gb2)
        dz1 = torch.bmm(dz2, v.w2, out=v.dh1)
        dz1.sub_(torch.mul(v.h1, v.h1, out=v.tmp1).mul_(dz1))
        torch.bmm(v.dh1t, v.x, out=v.gw1)
        torch.sum(dz1, 1, out=v.gb1)

    def adam(self, v: _Prefix) -> None:
        """torch.optim.Adam's step on the active networks at once (its fused kernel; per-network step counts)."""
        v.step_count.add_(1)
        torch._fused_adam_(v.params, v.grads, v.exp_avgs, v.exp_avg_sqs, [], v.step_counts, lr=self.lr,
                           beta1=self.config.adam_beta1, beta2=self.config.adam_beta2, weight_decay=0.0,
                           eps=self.config.adam_eps, amsgrad=False, maximize=False)


class _Prefix:
    """The views of a stack's first m networks that a step uses: layers, gradients, activations and the packed
    row columns (parts of width 1 keep a trailing dimension of 1)."""

    def __init__(self, stack: _Stack, m: int) -> None:
        batch = stack.batch
        self.size = m * batch
        self.rows = stack.row_buffer[: self.size]
        rows = self.rows.view(m, batch, -1)
        bounds = np.concatenate([[0], np.cumsum(stack.part_widths)])
        self.parts = [rows[:, :, a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        self.x = self.parts[0]
        self.b1, self.b2, self.b3 = (b[:m].unsqueeze(1) for b in (stack.b1, stack.b2, stack.b3))
        self.w1t, self.w2t, self.w3t = (w[:m].transpose(1, 2) for w in (stack.w1, stack.w2, stack.w3))
        self.w2, self.w3 = stack.w2[:m], stack.w3[:m]
        self.gw1, self.gb1, self.gw2, self.gb2, self.gw3, self.gb3 = (
            g[:m] for g in (stack.gw1, stack.gb1, stack.gw2, stack.gb2, stack.gw3, stack.gb3))
        self.h1, self.h2, self.dh1, self.dh2, self.tmp1, self.tmp2 = (
            t[:m] for t in (stack.h1, stack.h2, stack.dh1, stack.dh2, stack.tmp1, stack.tmp2))
        self.dh1t, self.dh2t = self.dh1.transpose(1, 2), self.dh2.transpose(1, 2)
        self.z3 = stack.z3[:m]
        self.dz3 = stack.dz3[:m]
        self.dz3t = self.dz3.transpose(1, 2)
        self.params, self.grads = stack.param_rows[:m], stack.grad_rows[:m]
        self.exp_avgs, self.exp_avg_sqs = stack.exp_avg_rows[:m], stack.exp_avg_sq_rows[:m]
        self.step_count, self.step_counts = stack.step_count[:m], stack.step_counts[:m]


def _tanh(doubled: torch.Tensor) -> torch.Tensor:
    """tanh(x) in place from 2x, as 2·sigmoid(2x) − 1 (torch's CPU sigmoid is ~3× faster than its tanh)."""
    return doubled.sigmoid_().mul_(2).sub_(1)


class _ActorStack(_Stack):
    """Packed row: input (padded) | log-mask (0 or _MASKED_LOGIT) | valid (1 or 0) | one-hot action | advantage |
    old log-prob | −1/batch (0 in the padding row)."""

    def __init__(self, agents: list[AgentId], nets: Networks, data: UpdateData, plan: Plan, config: PPOConfig) -> None:
        plans = [plan.actors[agent] for agent in agents]
        super().__init__([nets.actors[a].actor for a in agents], [nets.actor_optimizers[a] for a in agents],
                         [data.actors[a].inputs.shape[1] for a in agents],
                         [data.actors[a].masks.shape[1] for a in agents], plans, config)
        self.agents = agents
        columns: list[list[np.ndarray | float]] = []
        for agent, agent_plan in zip(agents, plans):
            d = data.actors[agent]
            n, actions = len(d), d.masks.shape[1]
            log_mask = np.full((n, self.out_max), _MASKED_LOGIT, d.inputs.dtype)
            log_mask[:, :actions][d.masks > 0] = 0.0
            valid = (log_mask == 0.0).astype(d.inputs.dtype)
            one_hot = np.zeros((n, self.out_max), d.inputs.dtype)
            one_hot[np.arange(n), d.actions] = 1.0
            columns.append([d.inputs, log_mask, valid, one_hot, d.advantages, d.old_log_probs,
                            -1.0 / max(agent_plan.shape[1], 1)])
        self.pack([self.in_max, self.out_max, self.out_max, self.out_max, 1, 1, 1], columns, plans)
        self.ratios = torch.empty(self.max_steps, self.n, max(self.batch, 1), 1, dtype=self.dtype)

    def step(self, s: int) -> None:
        v = self.prefix(s)
        _, log_mask, valid, one_hot, advantage, old_log_prob, scale = v.parts
        self.hidden(v)
        log_pi = torch.baddbmm(v.b3, v.h2, v.w3t, out=v.z3)
        log_pi = torch.log_softmax(log_pi.add_(log_mask), -1)
        # exp of the masked entries' ~−1e30 takes torch's slow path (measured: 190 µs instead of 16 µs a step):
        # clamped, then the masked ones set to exactly 0 (a valid π below e^−80 counts as e^−80: nothing)
        pi = torch.exp(torch.clamp(log_pi, min=_EXP_FLOOR, out=v.dz3), out=v.dz3).mul_(valid)
        log_ratio = (log_pi * one_hot).sum(-1, keepdim=True).sub_(old_log_prob)
        ratio = torch.exp(log_ratio, out=self.ratios[s, : len(v.params)])
        surrogate = ratio * advantage
        clipped = torch.clamp(ratio, 1 - self.config.clip, 1 + self.config.clip).mul_(advantage)
        # d(−mean min(ρA, clip(ρ)A))/d log π̂(a) = −ρA/batch where the unclipped term is the minimum, else 0
        coefficient = surrogate.mul_(surrogate <= clipped).mul_(scale)
        if self.config.ent_coef:
            # d(−c·mean H)/dz_j = (c/batch)·π_j·(log π_j + H), H = −Σ π log π
            entropy = -(pi * log_pi).sum(-1, keepdim=True)
            entropy_term = (pi * (log_pi + entropy)).mul_(scale * -self.config.ent_coef)
        dz3 = pi.neg_().add_(one_hot).mul_(coefficient)  # (onehot − π)·coefficient
        if self.config.ent_coef:
            dz3.add_(entropy_term)
        self.backward(v)
        self.adam(v)


class _CriticStack(_Stack):
    """Packed row: input (padded) | return C | 2·vf_coef/batch (0 in the padding row)."""

    def __init__(self, keys: list[str], nets: Networks, data: UpdateData, plan: Plan, config: PPOConfig) -> None:
        plans = [plan.critics[key] for key in keys]
        super().__init__([nets.critics[k].critic for k in keys], [nets.critic_optimizers[k] for k in keys],
                         [data.critics[k].inputs.shape[1] for k in keys], [1] * len(keys), plans, config)
        self.keys = keys
        columns: list[list[np.ndarray | float]] = [
            [data.critics[key].inputs, data.critics[key].returns, 2.0 * config.vf_coef / max(key_plan.shape[1], 1)]
            for key, key_plan in zip(keys, plans)]
        self.pack([self.in_max, 1, 1], columns, plans)
        self.values = torch.empty(self.max_steps, self.n, max(self.batch, 1), 1, dtype=self.dtype)

    def step(self, s: int) -> None:
        v = self.prefix(s)
        _, target, scale = v.parts
        self.hidden(v)
        value = torch.baddbmm(v.b3, v.h2, v.w3t, out=self.values[s, : len(v.params)])
        torch.sub(value, target, out=v.dz3).mul_(scale)  # d(vf·mean (V − C)²)/dV
        self.backward(v)
        self.adam(v)


def _by_steps(keys: list, plans: dict) -> list:
    """Keys ordered by their number of steps, most first (stable), so that the active networks form a prefix."""
    return sorted(keys, key=lambda key: -len(plans[key]))


def _run_lane(stacks: list[_Stack]) -> None:
    """The stacks' steps, interleaved: step s of every stack that has one, for s = 0, 1, …"""
    with torch.no_grad():
        for s in range(max(stack.max_steps for stack in stacks)):
            for stack in stacks:
                if s < stack.max_steps:
                    stack.step(s)


def fast_update(nets: Networks, data: UpdateData, plan: Plan, config: PPOConfig, threads: int = 2
                ) -> dict[str, float]:
    """The same update as reference_update (same numbers up to float rounding), stacked and without autograd; with
    threads >= 2 the critics' and the actors' chains run on two threads."""
    agents = _by_steps([a for a in data.actors if len(plan.actors[a])], plan.actors)
    keys = _by_steps([k for k in data.critics if len(plan.critics[k])], plan.critics)
    actors = _ActorStack(agents, nets, data, plan, config) if agents else None
    critics = _CriticStack(keys, nets, data, plan, config) if keys else None
    lanes = [[stack] for stack in (critics, actors) if stack is not None]
    if threads < 2 and len(lanes) == 2:
        lanes = [lanes[0] + lanes[1]]
    # each lane computes on its own thread (torch ops release the GIL)
    with single_threaded_torch(), ThreadPoolExecutor(len(lanes) - 1) if len(lanes) > 1 else nullcontext() as pool:
        others = [pool.submit(_run_lane, lane) for lane in lanes[1:]] if pool is not None else []
        _run_lane(lanes[0])
        for other in others:
            other.result()
    ratios: dict[AgentId, np.ndarray] = {}
    values: dict[str, np.ndarray] = {}
    if actors is not None:
        actors.store()
        ratios = {a: actors.ratios[: len(plan.actors[a]), i, : plan.actors[a].shape[1], 0].numpy().copy()
                  for i, a in enumerate(agents)}
    if critics is not None:
        critics.store()
        values = {k: critics.values[: len(plan.critics[k]), i, : plan.critics[k].shape[1], 0].numpy().copy()
                  for i, k in enumerate(keys)}
    return _diagnostics(data, plan, config, ratios, values)

"""The learner: the four actors, the critic(s), their Adam optimisers and schedules, and one PPO update per
iteration's dataset (AOPE_SPEC.md §16.3–16.5). Framework-agnostic for the training loop:

    learner = Learner("cdsc", VecSimulator(orders, 1).dims, make_config("cdsc", "paper"), seed=1)
    diagnostics = learner.update(read_dataset(bag))          # stable keys, see aope_trainer.ppo.update
    learner.actor_state_dicts()                               # {AgentId: Actor state_dict}: what checkpoints store
    torch.save(learner.state_dict(), path)                    # full resume state; Learner.load_state_dict

Critics: CDSC (and cdsc-mc) one shared critic on the global state (key SHARED_CRITIC); CDIC one per agent on the global
state; ILLR and ILGR one per agent on the agent's actor input (keys = agent names). V at collection time is
recomputed from the stored inputs with the current critic(s) before the update (the critic that collected is the
current one: PPO is on-policy, and bags carry no values). Returns and advantages are per episode: per-agent MC with
the rewards × 100/n_i (ILLR, ILGR, CDIC), or the asynchronous GAE over the joint sequence with the advantages
× 100/N for the actors (CDSC; λ from the config, 1 for cdsc-mc).

Seeding: torch.Generator().manual_seed(seed) draws the initial weights (actors FR, PC, PR1, PR2, then the critics
in key order); numpy.random.default_rng(seed) draws the minibatch shuffles. No global RNG is touched.
Learning rates: base × lr_decay^(updates // lr_decay_every), set before each update (the original steps its
schedulers once after each update).
CDSC's per-agent explained variance compares the shared critic's values at collection time with the returns on
that agent's transitions (the critic's minibatches mix agents).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from aope_agents.learned.frameworks import SHARED_CRITIC, framework_spec
from aope_interfaces_py.agents import AgentId, agent_from_name
from aope_sim_node.sim.simulator import Dimensions
from aope_trainer.data.dataset import Dataset
from aope_trainer.ppo.config import PPOConfig
from aope_trainer.ppo.maths import async_gae_segments, explained_variance, mc_returns_segments, scaled_rewards
from aope_trainer.ppo.networks import Actor, Critic
from aope_trainer.ppo.update import (
    ActorData,
    CriticData,
    Networks,
    UpdateData,
    critic_values,
    draw_plan,
    fast_update,
    reference_update,
    single_threaded_torch,
)

__all__ = ["Learner"]

StateDict = dict[str, torch.Tensor]


def _f32(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32)


class Learner:
    """Networks, optimisers, schedules and shuffles of one training run (see the module docstring)."""

    def __init__(self, framework: str, dims: Dimensions, config: PPOConfig, seed: int) -> None:
        self.framework = framework_spec(framework)
        self.config = config
        self.seed = int(seed)
        self.dims = dims
        self.iteration = 0
        """updates done so far"""
        self.torch_generator = torch.Generator().manual_seed(self.seed)
        self.shuffle_rng = np.random.default_rng(self.seed)
        hidden, generator = config.hidden, self.torch_generator
        with single_threaded_torch():  # the orthogonal init's QR decompositions
            actors = {agent: Actor(dims.actor_input[agent], dims.n_actions[agent], hidden, generator)
                      for agent in AgentId}
            if self.framework.shared_critic:
                critics = {SHARED_CRITIC: Critic(dims.global_state, hidden, generator)}
            else:
                critics = {agent.name: Critic(dims.global_state if self.framework.critic_on_global_state
                                              else dims.actor_input[agent], hidden, generator) for agent in AgentId}
        self.nets = Networks(
            actors=actors, critics=critics,
            actor_optimizers={a: self._adam(net, config.lr_actor) for a, net in actors.items()},
            critic_optimizers={k: self._adam(net, config.lr_critic) for k, net in critics.items()},
        )

    def _adam(self, module: torch.nn.Module, lr: float) -> torch.optim.Adam:
        return torch.optim.Adam(module.parameters(), lr=lr, betas=(self.config.adam_beta1, self.config.adam_beta2),
                                eps=self.config.adam_eps)

    # ------------------------------------------------------------------------------------------------ update

    def update(self, data: Dataset, *, reference: bool = False) -> dict[str, float]:
        """One PPO update on an iteration's dataset; `reference` runs the plain implementation instead."""
        prepared, extra = self.prepare(data)
        factor = self.config.lr_factor(self.iteration)
        for optimizer in self.nets.actor_optimizers.values():
            optimizer.param_groups[0]["lr"] = self.config.lr_actor * factor
        for optimizer in self.nets.critic_optimizers.values():
            optimizer.param_groups[0]["lr"] = self.config.lr_critic * factor
        plan = draw_plan(prepared, self.config, self.shuffle_rng)
        diagnostics = (reference_update if reference else fast_update)(self.nets, prepared, plan, self.config)
        self.iteration += 1
        return {**diagnostics, **extra, "transitions": float(data.n_transitions)}

    def _values(self, key: str, inputs: np.ndarray) -> np.ndarray:
        # one large forward pass over the iteration, compiled, on two threads (bitwise the same values)
        return critic_values(self.nets.critics[key], _f32(inputs)).astype(np.float64)

    def _check_dims(self, data: Dataset) -> None:
        if data.joint is None or not data.n_transitions:
            raise ValueError(f"{data.path}: no complete episode to learn from")
        for agent in AgentId:
            transitions = data.agent(agent)
            got = (transitions.actor_input.shape[1], transitions.mask.shape[1], transitions.global_state.shape[1])
            expected = (self.dims.actor_input[agent], self.dims.n_actions[agent], self.dims.global_state)
            if got != expected:
                raise ValueError(f"{data.path}: {agent.name} transitions have (actor input, actions, global state) "
                                 f"sizes {got}, the learner's networks {expected} (another order set?)")

    def prepare(self, data: Dataset) -> tuple[UpdateData, dict[str, float]]:
        """The update's inputs: critic values at collection time, returns and scaled advantages per episode."""
        self._check_dims(data)
        config, spec = self.config, self.framework
        actors: dict[AgentId, ActorData] = {}
        critics: dict[str, CriticData] = {}
        extra: dict[str, float] = {}
        n_episodes = len(data.episodes)

        def actor_data(agent: AgentId, advantages: np.ndarray) -> ActorData:
            t = data.agent(agent)
            return ActorData(_f32(t.actor_input), _f32(t.mask), t.action.astype(np.int64), _f32(t.log_prob),
                             _f32(advantages))

        if spec.shared_critic:
            joint = data.joint
            if joint is None:
                raise ValueError(f"{data.path}: no joint sequence")
            counts = np.bincount(joint.episode, minlength=n_episodes)
            values = self._values(SHARED_CRITIC, joint.global_state)
            returns, advantages = async_gae_segments(joint.frame, values, joint.reward, counts, config.lam,
                                                     config.gamma, config.zeta_ticks)
            critics[SHARED_CRITIC] = CriticData(_f32(joint.global_state), _f32(returns))
            actor_advantages = scaled_rewards(advantages, counts)  # × 100/N per episode, as the rewards of §15.4
            for agent in AgentId:
                rows = joint.agent == agent
                t = data.agent(agent)
                if not (np.array_equal(joint.k[rows], t.k) and np.array_equal(joint.episode[rows], t.episode)):
                    raise ValueError(f"{data.path}: {agent.name}'s transitions are not in joint-sequence order")
                actors[agent] = actor_data(agent, actor_advantages[rows])
                extra[f"{agent.name}_explained_variance"] = explained_variance(returns[rows], values[rows])
            return UpdateData(spec, actors, critics), extra
        for agent in AgentId:
            t = data.agent(agent)
            counts = np.bincount(t.episode, minlength=n_episodes)
            inputs = t.global_state if spec.critic_on_global_state else t.actor_input
            values = self._values(agent.name, inputs)
            returns, advantages = mc_returns_segments(t.frame, scaled_rewards(t.rewards[spec.reward], counts), values,
                                                      counts, config.gamma, config.zeta_ticks)
            critics[agent.name] = CriticData(_f32(inputs), _f32(returns))
            actors[agent] = actor_data(agent, advantages)
        return UpdateData(spec, actors, critics), extra

    # ------------------------------------------------------------------------------------------------ weights

    def actor_state_dicts(self) -> dict[AgentId, StateDict]:
        """Each agent's Actor state_dict (actor.0.weight … actor.4.bias), float32 CPU copies."""
        return {agent: _copy(actor.state_dict()) for agent, actor in self.nets.actors.items()}

    def critic_state_dicts(self) -> dict[str, StateDict]:
        """Each Critic's state_dict (critic.0.weight …): key "shared" for CDSC, agent names otherwise."""
        return {key: _copy(critic.state_dict()) for key, critic in self.nets.critics.items()}

    def load_weights(self, actors: dict[Any, dict[str, Any]], critics: dict[str, dict[str, Any]]) -> None:
        """Start from a checkpoint's weights, tensors or numpy arrays (strict: every key and shape must match);
        optimisers stay as they are."""
        named = {(a if isinstance(a, AgentId) else agent_from_name(str(a))): sd for a, sd in actors.items()}
        if set(named) != set(self.nets.actors) or set(critics) != set(self.nets.critics):
            raise ValueError(f"load_weights: expected actors {[a.name for a in AgentId]} and critics "
                             f"{sorted(self.nets.critics)}, got {sorted(a.name for a in named)} and {sorted(critics)}")
        for agent, state in named.items():
            self.nets.actors[agent].load_state_dict(_tensors(state))
        for key, state in critics.items():
            self.nets.critics[key].load_state_dict(_tensors(state))

    # ------------------------------------------------------------------------------------------------ resume

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs to continue bit for bit (loadable with torch.load(weights_only=True))."""
        nets = self.nets
        return {
            "framework": self.framework.name,
            "seed": self.seed,
            "iteration": self.iteration,
            "actors": {a.name: sd for a, sd in self.actor_state_dicts().items()},
            "critics": self.critic_state_dicts(),
            "actor_optimizers": {a.name: opt.state_dict() for a, opt in nets.actor_optimizers.items()},
            "critic_optimizers": {k: opt.state_dict() for k, opt in nets.critic_optimizers.items()},
            "shuffle_rng": self.shuffle_rng.bit_generator.state,
            "torch_generator": self.torch_generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("framework") != self.framework.name:
            raise ValueError(f"learner state of framework {state.get('framework')!r} cannot resume a "
                             f"{self.framework.name!r} learner")
        self.load_weights(state["actors"], state["critics"])
        for name, optimizer_state in state["actor_optimizers"].items():
            self.nets.actor_optimizers[agent_from_name(name)].load_state_dict(optimizer_state)
        for key, optimizer_state in state["critic_optimizers"].items():
            self.nets.critic_optimizers[key].load_state_dict(optimizer_state)
        self.iteration = int(state["iteration"])
        self.seed = int(state["seed"])
        self.shuffle_rng.bit_generator.state = state["shuffle_rng"]
        self.torch_generator.set_state(state["torch_generator"])


def _tensors(state: dict[str, Any]) -> StateDict:
    """A state_dict of tensors (read_checkpoint gives numpy arrays)."""
    return {key: torch.as_tensor(value) for key, value in state.items()}


def _copy(state: StateDict) -> StateDict:
    return {key: value.detach().to("cpu", torch.float32).clone() for key, value in state.items()}

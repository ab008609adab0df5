"""The §16.1 networks declared from the spec (not through aope_agents), seeded orthogonal initialisation, and
checkpoints of random weights for the learned-policy tests."""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from aope_agents.learned.checkpoint import (
    SHARED_CRITIC,
    CheckpointDims,
    CheckpointMeta,
    shared_critic,
    write_checkpoint,
)
from aope_interfaces_py.agents import AGENT_NAMES
from aope_sim_node.sim.orders import OrderSet

HIDDEN = 128


def _init(layers: nn.Sequential, output_gain: float, generator: torch.Generator) -> None:
    """§16.1: orthogonal weights, gain √2 for the hidden layers and output_gain for the last; biases 0."""
    linears = [module for module in layers if isinstance(module, nn.Linear)]
    for i, linear in enumerate(linears):
        nn.init.orthogonal_(linear.weight, gain=output_gain if i == len(linears) - 1 else math.sqrt(2),
                            generator=generator)
        nn.init.zeros_(linear.bias)


def _mlp(n_in: int, n_out: int) -> list[nn.Module]:
    return [nn.Linear(n_in, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, n_out)]


class Actor(nn.Module):
    """The authors' Actor: Linear → tanh → Linear → tanh → Linear → softmax, in `self.actor`."""

    def __init__(self, n_in: int, n_actions: int, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.actor = nn.Sequential(*_mlp(n_in, n_actions), nn.Softmax(dim=-1))
        if generator is not None:
            _init(self.actor, 0.01, generator)


class Critic(nn.Module):
    """The authors' Critic: Linear → tanh → Linear → tanh → Linear(1), in `self.critic`."""

    def __init__(self, n_in: int, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.critic = nn.Sequential(*_mlp(n_in, 1))
        if generator is not None:
            _init(self.critic, 1.0, generator)


class ActorCritic(nn.Module):
    """The authors' per-agent module of ILLR, ILGR and CDIC: `self.actor`, then `self.critic`."""

    def __init__(self, n_in: int, n_actions: int, critic_in: int) -> None:
        super().__init__()
        self.actor = nn.Sequential(*_mlp(n_in, n_actions), nn.Softmax(dim=-1))
        self.critic = nn.Sequential(*_mlp(critic_in, 1))


def random_networks(orders: OrderSet, framework: str, seed: int, output_gain: float | None = None
                    ) -> tuple[dict[str, Actor], dict[str, Critic]]:
    """Seeded §16.1 actors and critics for the order set; output_gain overrides the actors' 0.01 (sharper π)."""
    generator = torch.Generator().manual_seed(seed)
    dims = CheckpointDims.of(orders)
    actors = {name: Actor(dims.actor_input[a], dims.n_actions[a], generator) for a, name in enumerate(AGENT_NAMES)}
    if output_gain is not None:
        for actor in actors.values():
            nn.init.orthogonal_(actor.actor[4].weight, gain=output_gain, generator=generator)
    if shared_critic(framework):
        critics = {SHARED_CRITIC: Critic(dims.global_state, generator)}
    else:
        critics = {name: Critic(dims.critic_input(framework, a), generator) for a, name in enumerate(AGENT_NAMES)}
    return actors, critics


def make_checkpoint(directory: Path, orders: OrderSet, framework: str = "cdsc", seed: int = 0, iteration: int = 0,
                    output_gain: float | None = None) -> CheckpointMeta:
    actors, critics = random_networks(orders, framework, seed, output_gain)
    meta = CheckpointMeta.for_orders(framework, orders, hyper_parameters={"lr_actor": 3e-4}, iteration=iteration,
                                     seed=seed, code_revision="test")
    return write_checkpoint(directory, meta, {name: actor.state_dict() for name, actor in actors.items()},
                            {name: critic.state_dict() for name, critic in critics.items()})

"""The §16.1 networks, named as in the authors' PPO code so that state_dicts are interchangeable:

    Actor.actor   = Sequential(Linear(in, h), Tanh, Linear(h, h), Tanh, Linear(h, n_actions), Softmax(-1))
                    → keys actor.0.weight, actor.0.bias, actor.2.*, actor.4.*
    Critic.critic = Sequential(Linear(in, h), Tanh, Linear(h, h), Tanh, Linear(h, 1))
                    → keys critic.0.*, critic.2.*, critic.4.*

float32; orthogonal weights with gain √2 (hidden layers), 0.01 (actor output) and 1.0 (critic output), zero biases,
drawn from the torch.Generator passed in (no global RNG). These state_dicts are what checkpoints store.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["Actor", "Critic", "masked_log_prob"]

HIDDEN_GAIN = math.sqrt(2.0)
ACTOR_OUTPUT_GAIN = 0.01
CRITIC_OUTPUT_GAIN = 1.0


def _mlp(n_inputs: int, n_outputs: int, hidden: int, output_gain: float, generator: torch.Generator | None
         ) -> list[nn.Module]:
    layers = [nn.Linear(n_inputs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
              nn.Linear(hidden, n_outputs)]
    for layer, gain in zip(layers[::2], (HIDDEN_GAIN, HIDDEN_GAIN, output_gain)):
        if not isinstance(layer, nn.Linear):
            raise TypeError(f"expected a Linear layer, got {layer!r}")
        nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
        nn.init.zeros_(layer.bias)
    return layers


class Actor(nn.Module):
    """One agent's policy: action probabilities of an actor input (§14: obs ++ mask ++ frame/5e4)."""

    def __init__(self, n_inputs: int, n_actions: int, hidden: int = 128, generator: torch.Generator | None = None
                 ) -> None:
        super().__init__()
        self.actor = nn.Sequential(*_mlp(n_inputs, n_actions, hidden, ACTOR_OUTPUT_GAIN, generator), nn.Softmax(-1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.actor(x)


class Critic(nn.Module):
    """A state-value network: V of a critic input (global state or actor input), shape [..., 1]."""

    def __init__(self, n_inputs: int, hidden: int = 128, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.critic = nn.Sequential(*_mlp(n_inputs, 1, hidden, CRITIC_OUTPUT_GAIN, generator))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)


def masked_log_prob(probs: torch.Tensor, mask: torch.Tensor, action: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """(log π̂(action), entropy of π̂) of §16.2: q = p ⊙ mask, π̂ = q / Σq (the original's Categorical of q)."""
    q = probs * mask
    pi = q / q.sum(-1, keepdim=True)
    valid = pi > 0
    # log 1 = 0 at masked-out actions: no −inf enters the entropy or its gradient
    log_pi = torch.log(torch.where(valid, pi, torch.ones_like(pi)))
    log_prob = log_pi.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    entropy = -(pi * log_pi).sum(-1)
    return log_prob, entropy

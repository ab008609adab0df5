"""critic_probe.sh: what a checkpoint's critics make of a bag's transitions — why an explained variance is what it is.

    python -m aope_trainer.evaluation.critic_probe --checkpoint RUN@best --bag runs/x/bags/iter_004159 --orders LM

For each critic of the checkpoint's framework, on the critic inputs and returns the learner computes from the bag
(the same `Learner.prepare` as training), prints the returns' and the values' mean ± std, the explained variance,
the share of second-layer tanh units saturated (|h| > 0.999) and the share that are constant over every input: a
critic whose second layer is constant predicts one value for all states, so its explained variance is exactly 0.
`--refit N` also fits a fresh critic (the run's seed, Adam at the preset's critic learning rate, its epochs and
minibatch) for N passes over the same data, once on the returns as they are and once on the returns × `--scale`,
and prints the explained variance it reaches: a critic that learns the scaled targets but not the raw ones fails
on their scale, not on the data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from aope_agents.learned.checkpoint import CheckpointError, read_checkpoint, resolve_checkpoint
from aope_interfaces_py.cli import command_main, option
from aope_sim_node.sim.orders import OrderDataError, OrdersConfig
from aope_sim_node.sim.simulator import Dimensions
from aope_trainer.data.dataset import read_dataset
from aope_trainer.ppo.config import PPOConfig
from aope_trainer.ppo.learner import Learner
from aope_trainer.ppo.maths import explained_variance
from aope_trainer.ppo.networks import Critic

__all__ = ["CriticProbeConfig", "main", "probe_critic", "refit_explained_variance"]

_SATURATED = 0.999
"""|tanh| above this counts as saturated: its gradient is below 0.002 of the unsaturated one"""


@dataclass(frozen=True, kw_only=True)
class CriticProbeConfig(OrdersConfig):
    checkpoint: str = option(help="checkpoint directory, RUN (its latest), RUN@best or RUN@iter=N")
    bag: str = option(help="bag directory of episodes to probe on (e.g. RUN/bags/iter_NNNNNN)")
    refit: int = option(0, help="also fit fresh critics for this many passes over the data (0: no)")
    scale: float = option(0.01, help="target scale of the second refit")


def _hidden(critic: Critic, inputs: torch.Tensor) -> torch.Tensor:
    layers = critic.critic
    return torch.tanh(layers[2](torch.tanh(layers[0](inputs))))


def probe_critic(critic: Critic, inputs: np.ndarray, returns: np.ndarray) -> dict[str, float]:
    """Returns and values, their explained variance, and the second layer's saturated and constant shares."""
    x = torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float32))
    with torch.no_grad():
        hidden = _hidden(critic, x)
        values = critic(x).squeeze(-1).double().numpy()
    return {"returns_mean": float(returns.mean()), "returns_std": float(returns.std()),
            "values_mean": float(values.mean()), "values_std": float(values.std()),
            "explained_variance": explained_variance(returns, values),
            "saturated": float((hidden.abs() > _SATURATED).double().mean()),
            "constant_units": float((hidden.std(0) == 0).double().mean())}


def refit_explained_variance(inputs: np.ndarray, returns: np.ndarray, config: PPOConfig, seed: int, passes: int
                             ) -> float:
    """Explained variance of a fresh critic after `passes` × critic_epochs Adam epochs of MSE on the returns."""
    generator = torch.Generator().manual_seed(seed)
    critic = Critic(inputs.shape[1], config.hidden, generator)
    optimizer = torch.optim.Adam(critic.parameters(), lr=config.lr_critic, eps=config.adam_eps,
                                 betas=(config.adam_beta1, config.adam_beta2))
    x = torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float32))
    y = torch.from_numpy(returns.astype(np.float32))
    order = np.random.default_rng(seed)
    for _ in range(passes * config.critic_epochs):
        permutation = torch.from_numpy(order.permutation(len(y)))
        for start in range(0, len(y) - config.minibatch + 1, config.minibatch):
            batch = permutation[start:start + config.minibatch]
            loss = torch.nn.functional.mse_loss(critic(x[batch]).squeeze(-1), y[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    with torch.no_grad():
        return explained_variance(returns, critic(x).squeeze(-1).double().numpy())


def _as_tensors(states: dict[str, dict[str, object]]) -> dict[str, dict[str, torch.Tensor]]:
    return {name: {key: torch.as_tensor(value) for key, value in state.items()} for name, state in states.items()}


def _run(config: CriticProbeConfig, argv: list[str]) -> int:
    checkpoint = read_checkpoint(resolve_checkpoint(config.checkpoint))
    meta = checkpoint.meta
    orders = config.load_orders()
    ppo = PPOConfig(**meta.hyper_parameters)  # the run's own (asdict of its PPOConfig)
    learner = Learner(meta.framework, Dimensions(orders), ppo, meta.seed)
    learner.load_weights(_as_tensors(checkpoint.actors), _as_tensors(checkpoint.critics))
    prepared, _ = learner.prepare(read_dataset(config.bag))
    print(f"{meta.framework} checkpoint at iteration {meta.iteration} on {config.bag}")
    for name, data in prepared.critics.items():
        returns = data.returns.astype(np.float64)
        probe = probe_critic(learner.nets.critics[name], data.inputs, returns)
        line = (f"{name:>6}: {len(returns)} transitions; returns {probe['returns_mean']:.4g} ± {probe['returns_std']:.4g},"
                f" values {probe['values_mean']:.4g} ± {probe['values_std']:.3g}; explained variance"
                f" {probe['explained_variance']:.4f}; second layer: {probe['saturated']:.1%} saturated,"
                f" {probe['constant_units']:.1%} of units constant")
        if config.refit:
            raw = refit_explained_variance(data.inputs, returns, ppo, meta.seed, config.refit)
            scaled = refit_explained_variance(data.inputs, returns * config.scale, ppo, meta.seed, config.refit)
            line += f"; refit ({config.refit} passes): {raw:.3f} raw, {scaled:.3f} with targets × {config.scale:g}"
        print(line)
    return 0


main = command_main(CriticProbeConfig, "critic_probe.sh", __doc__, _run,
                    errors=(CheckpointError, OrderDataError, ValueError))


if __name__ == "__main__":
    raise SystemExit(main())

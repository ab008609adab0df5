"""What the training loop takes from the layers below: the learner (aope_trainer.ppo), the acting policies and
the checkpoint files (aope_agents.learned), joined here so the loop reads as a loop."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aope_agents.learned.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    RunCheckpoints,
    read_checkpoint,
    write_checkpoint,
)
from aope_agents.learned.frameworks import FRAMEWORKS, framework_spec
from aope_agents.learned.policy import learned_policy
from aope_agents.policies.errors import PolicyError
from aope_agents.policies.policy import PolicySource
from aope_agents.policies.registry import JointPolicy
from aope_interfaces_py.provenance import code_revision
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.orders import OrderSet
from aope_trainer.data.dataset import Dataset
from aope_trainer.ppo.config import PPOConfig, make_config, preset_differences
from aope_trainer.ppo.learner import Learner

__all__ = [
    "FRAMEWORKS",
    "JointPolicy",
    "OffPolicyBagError",
    "Resumed",
    "RunCheckpointer",
    "Snapshot",
    "acting_policy",
    "check_framework",
    "check_on_policy",
    "framework_spec",
    "new_learner",
    "ppo_config",
    "preset_differences",
]

TRAINER_STATE = "trainer_state.pt"
"""the extra file of a run's checkpoints: the learner's resume state and the loop's best score"""


def _copied(value: Any) -> Any:
    """A state with its tensors and arrays copied (its other values are immutable): what later in-place steps leave
    as it is, at a fraction of copy.deepcopy's time (measured: 0.7–4 ms against 30–170 ms for a CDSC learner)."""
    if isinstance(value, torch.Tensor):
        return value.clone()
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, dict):
        return {key: _copied(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_copied(item) for item in value)
    return value


def _without_weights(state: dict[str, Any]) -> dict[str, Any]:
    """A learner state without its networks' weights, which a checkpoint holds as its own files."""
    return {key: value for key, value in state.items() if key not in ("actors", "critics")}


class OffPolicyBagError(PolicyError, ValueError):
    """A bag handed to --from that was not recorded with the run's current policies (PPO is on-policy)."""


def check_framework(name: str) -> None:
    if name not in FRAMEWORKS:
        raise ValueError(f"--framework must be one of {', '.join(FRAMEWORKS)}, got {name!r}")


def ppo_config(framework: str, preset: str, lam: float | None) -> PPOConfig:
    return make_config(framework, preset, lam)


def new_learner(framework: str, dims: object, config: PPOConfig, seed: int) -> Learner:
    return Learner(framework, dims, config, seed)


def acting_policy(learner: Learner, framework: str, orders: OrderSet, source: str = "train") -> JointPolicy:
    """The learner's current actors as the four agents' (sampling) policies, ids as any learned policy's."""
    actors = learner.actor_state_dicts()
    return JointPolicy(tuple(learned_policy(agent, framework, orders.name, actors[agent], False,  # type: ignore[arg-type]
                                            PolicySource(spec=source, path=source)) for agent in AgentId))


def check_on_policy(data: Dataset, policy: JointPolicy) -> None:
    """Refuse a bag any of whose transitions were answered by another policy than the run's current one."""
    for agent in AgentId:
        if agent not in data.agents:
            continue
        expected = policy[agent].policy_id
        found = sorted(set(np.asarray(data.agents[agent].policy, dtype=object).tolist()) - {expected})
        if found:
            raise OffPolicyBagError(f"{data.path}: {AGENT_NAMES[agent]} decisions were answered by"
                                    f" {', '.join(map(str, found))}, not by the run's current policy {expected}"
                                    f" (PPO learns on-policy: record the bag with the run's latest checkpoint)")


@dataclass(frozen=True)
class Resumed:
    iteration: int
    best: float | None


@dataclass(frozen=True)
class Snapshot:
    """A run's state after `iteration` updates, copied (a later update leaves it as it is): what its checkpoints
    hold — the weights and the resume state (the learner's optimisers, schedules and generators, the best score)."""

    iteration: int
    actors: dict[str, Any]
    critics: dict[str, Any]
    extra: dict[str, Any]


class RunCheckpointer:
    """Writes a run's checkpoints (latest, periodic, best) and reads them back to resume."""

    def __init__(self, run_dir: Path, framework: str, orders: OrderSet, config: PPOConfig, seed: int) -> None:
        self.checkpoints = RunCheckpoints(run_dir)
        self.framework, self.orders, self.config, self.seed = framework, orders, config, seed
        self.revision = code_revision()
        """the code revision this call trains with"""

    def snapshot(self, learner: Learner, iteration: int, best: float | None) -> Snapshot:
        # the weights are copies already; the optimisers' state holds the optimisers' own tensors
        state = _copied(_without_weights(learner.state_dict()))
        return Snapshot(iteration, self._actors(learner), learner.critic_state_dicts(),
                        {TRAINER_STATE: {"learner": state, "best": best}})

    def save(self, snapshot: Snapshot, periodic: bool, is_best: bool, latest: bool) -> None:
        self.checkpoints.save(self._meta(snapshot.iteration), snapshot.actors, snapshot.critics, extra=snapshot.extra,
                              periodic=periodic, best=is_best, latest=latest)

    def save_acting(self, learner: Learner, iteration: int, directory: Path) -> None:
        """The weights after `iteration` updates as a plain checkpoint (no resume state): what agent nodes load."""
        write_checkpoint(directory, self._meta(iteration), self._actors(learner), learner.critic_state_dicts())

    def _meta(self, iteration: int) -> CheckpointMeta:
        return CheckpointMeta.for_orders(self.framework, self.orders, hyper_parameters=asdict(self.config),
                                         iteration=iteration, seed=self.seed, code_revision=self.revision,
                                         hidden=self.config.hidden)

    @staticmethod
    def _actors(learner: Learner) -> dict[str, object]:
        return {AGENT_NAMES[agent]: state for agent, state in learner.actor_state_dicts().items()}

    def resume(self, learner: Learner) -> Resumed:
        path = self.checkpoints.path("latest")
        if not path.is_dir():
            raise CheckpointError(f"--resume: {path} does not exist (nothing to resume)")
        checkpoint = read_checkpoint(path)
        meta = checkpoint.meta
        if (meta.framework, meta.orders_sha256, meta.seed) != (self.framework, self.orders.sha256, self.seed):
            raise CheckpointError(f"--resume: {path} is a {meta.framework} checkpoint of orders {meta.orders}"
                                  f" (sha256 {meta.orders_sha256[:12]}) and seed {meta.seed}; the command asks for"
                                  f" {self.framework} on {self.orders.name} (sha256 {self.orders.sha256[:12]}),"
                                  f" seed {self.seed}")
        state = checkpoint.load_extra(TRAINER_STATE)
        # the weights are the checkpoint's own files (float32, as the learner's); a state written before they were
        # left out of it carries the same bits again
        learner.load_state_dict({**state["learner"], "actors": checkpoint.actors, "critics": checkpoint.critics})
        return Resumed(meta.iteration, state["best"])

"""Collection over ROS 2 (train.sh --collect ros): a serving deployment that stays up across iterations
(aope_agents.deploy.serving, recording one bag per request).

The first collection starts the deployment (the simulator, the four agent nodes, the composed recorder) with the
iteration's acting checkpoint as the agents' policy. Each iteration then:

1. the new acting checkpoint is set as the `policy` parameter of the four agent nodes (a refusal is an error
   with the node's reason);
2. the collector waits until all four announce (policy_info) the policy ids of the run's current actors;
3. it sends the iteration's seeds on run_episodes (request id = the iteration);
4. the simulator says on run_episodes_done that the request's last episode ended, naming the request's bag,
   which the recorder closed before; the bag is moved to the trainer's place for the iteration's bag.

The deployment's logs stay in <RUN>/ros/<run id>/logs; it is stopped (SIGINT) when the run ends. A deployment
that exits, or a wait that runs out, is an error naming the deployment's log.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from aope_agents.deploy.serving import DeploymentError, ServingDeployment
from aope_agents.policies.registry import JointPolicy
from aope_interfaces_py.codec import RunEpisodesDoneMsg

__all__ = ["RosCollectionError", "RosCollector", "RosDeploymentConfig"]

RosCollectionError = DeploymentError
"""The deployment failed, refused a policy or did not answer in time."""


@dataclass(frozen=True)
class RosDeploymentConfig:
    """What the deployment is started with: the run's order set (as train.sh got it) and where it works."""

    orders: str
    locations: str | None
    t_ofs: float | None
    directory: Path
    """<RUN>/ros: one sub-directory per deployment (logs, the bags being recorded, the acting checkpoints)"""


class RosCollector:
    """Collects an iteration's episodes with a serving deployment; see the module docstring."""

    def __init__(self, config: RosDeploymentConfig) -> None:
        self.deployment = ServingDeployment(config.directory, config.orders, config.locations, config.t_ofs,
                                            record=True)
        self.home = self.deployment.home
        self._previous_acting: Path | None = None

    def acting_dir(self, iteration: int) -> Path:
        """Where the acting checkpoint of an iteration goes (one per iteration: a new spec for the agents)."""
        return self.home / "acting" / f"iter_{iteration:06d}"

    def collect(self, acting: Path, policy: JointPolicy, seeds: list[int], bag: Path, request_id: int) -> float:
        """Run `seeds` with the checkpoint in `acting` (whose actors are `policy`) and move their bag to `bag`;
        returns the wall seconds from the policy change to the closed bag."""
        started = time.perf_counter()
        self.deployment.use_policy(f"ckpt:{acting.resolve()}", policy)
        if self._previous_acting is not None:
            shutil.rmtree(self._previous_acting, ignore_errors=True)
        self._previous_acting = acting
        done = self.deployment.run(request_id, seeds).done
        if done.bag == RunEpisodesDoneMsg.NO_BAG:
            raise RosCollectionError(f"request {request_id} was done without a bag (is the recorder splitting "
                                     "its bags by request?)")
        bag.parent.mkdir(parents=True, exist_ok=True)
        Path(done.bag).rename(bag)
        return time.perf_counter() - started

    def close(self) -> None:
        """Stop the deployment and drop what it recorded after the last request."""
        self.deployment.close()
        for leftover in ("bags", "acting"):
            shutil.rmtree(self.home / leftover, ignore_errors=True)

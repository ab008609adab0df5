"""Learned policies: LearnedPolicy (the Policy protocol over aope_agents.learned.mlp) and the registry's kinds.

    ckpt:PATH[:greedy]        a checkpoint directory, a run directory (its latest), RUN@best or RUN@iter=N
    authors:DIR[:greedy]      the authors' files DIR/model_FR.pt … (CDSC's Actor or the IL frameworks' ActorCritic
                              state_dict per agent), or the latest model_<AGENT>_rs<S>_ts<T>_ep<N>.pt of one of
                              their training logs; only the actor.* parameters are used
    cdsc | cdsc-mc | cdic | ilgr | illr [:greedy]
                              the policy bundled for the order set in use (bundled/<framework>_<ORDERS>/)

Sampling is the default (as in the paper); `:greedy` takes argmax of q. Each agent's id is
`<framework>:<ORDERS>@<first 8 hex of its actor's weights_sha256>` (`…:greedy`), e.g. `cdsc:LM@1a2b3c4d`; the
authors' files, which carry no framework, give `authors:<ORDERS>@…`. Every kind needs the order set in use and
refuses, before anything runs, weights whose sizes (or, for checkpoints, orders id) do not fit it.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.learned.checkpoint import (
    FRAMEWORKS,
    CheckpointDims,
    CheckpointError,
    actor_keys,
    check_fits,
    read_checkpoint,
    read_state_dict,
    resolve_checkpoint,
    weights_sha256,
)
from aope_agents.learned.mlp import MaskedActor, as_float32
from aope_agents.learned.torch_file import is_legacy_torch_file
from aope_agents.policies.errors import NoValidActionError, PolicySpecError
from aope_agents.policies.policy import Policy, PolicyBatch, PolicyRequest, PolicySource
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.orders import OrderSet

__all__ = [
    "AUTHORS_CRITIC_FILE",
    "AUTHORS_FRAMEWORK",
    "BUNDLED_DIR",
    "GREEDY_SUFFIX",
    "LEARNED_KINDS",
    "LearnedPolicy",
    "authors_actor_files",
    "authors_model_file",
    "bundled_checkpoint",
    "learned_policy",
    "learned_policy_id",
    "needs_orders",
    "split_greedy",
]

BUNDLED_DIR = Path(__file__).resolve().parent / "bundled"
"""Trained checkpoints shipped with the code: BUNDLED_DIR/<framework>_<ORDERS>/."""

AUTHORS_FRAMEWORK = "authors"
"""The framework part of the ids of policies loaded from the authors' files (which do not say their framework)."""

AUTHORS_CRITIC_FILE = "model_critic.pt"
"""CDSC's shared critic in the authors' files (their Critic's state_dict)."""

GREEDY_SUFFIX = ":greedy"
_AUTHORS_LOG_FILE = re.compile(r"model_(FR|PC|PR1|PR2)_rs(\d+)_ts(\d+)_ep(\d+)\.pt")

AgentFactory = Callable[[AgentId], Policy]


def learned_policy_id(framework: str, orders_name: str, actor_sha256: str, greedy: bool) -> str:
    return f"{framework}:{orders_name}@{actor_sha256[:8]}" + (GREEDY_SUFFIX if greedy else "")


class LearnedPolicy:
    """One agent's actor answering its decisions: sampled from π̂ (counter-keyed, see mlp) or greedy."""

    needs_actor_input = True
    needs_rule_features = False

    def __init__(self, agent: AgentId, actor: MaskedActor, policy_id: str, greedy: bool,
                 source: PolicySource) -> None:
        self.agent = AgentId(agent)
        self.actor = actor
        self.greedy = greedy
        self.source = source
        self._policy_id = policy_id

    @property
    def policy_id(self) -> str:
        return self._policy_id

    def check_fits(self, agent: AgentId, n_actions: int, orders_name: str) -> None:
        """Nothing to check: resolve() checks the weights against the order set it is given."""

    def _check_agent(self, agent: AgentId) -> None:
        if agent != self.agent:
            raise PolicySpecError(f"policy {self.policy_id} is the actor of {AGENT_NAMES[self.agent]}, asked to"
                                  f" decide for {AGENT_NAMES[agent]}")

    def act(self, request: PolicyRequest) -> tuple[int, float]:
        self._check_agent(request.agent)
        if request.actor_input is None:
            raise ValueError(f"policy {self.policy_id} at k={request.k}: the request carries no actor_input")
        actions, log_probs = self._act(request.actor_input[None, :], request.mask[None, :],
                                       np.array([request.seed], np.int64), np.array([request.k], np.int64))
        return int(actions[0]), float(log_probs[0])

    def act_batch(self, batch: PolicyBatch) -> tuple[np.ndarray, np.ndarray]:
        self._check_agent(batch.agent)
        if batch.actor_inputs is None:
            raise ValueError(f"policy {self.policy_id}: the batch carries no actor_inputs")
        return self._act(batch.actor_inputs, batch.masks, batch.seeds, batch.ks)

    def _act(self, x: np.ndarray, masks: np.ndarray, seeds: np.ndarray, ks: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        try:
            return self.actor.act(x, masks, seeds, int(self.agent), ks, self.greedy)
        except ValueError as error:
            if "no valid action" in str(error):
                raise NoValidActionError(f"policy {self.policy_id}: {error}") from None
            raise ValueError(f"policy {self.policy_id}: {error}") from None


def split_greedy(argument: str) -> tuple[str, bool]:
    """(the argument without a :greedy suffix, whether it had one)"""
    if argument.endswith(GREEDY_SUFFIX):
        return argument[: -len(GREEDY_SUFFIX)], True
    return argument, False


def needs_orders(kind: str, orders: OrderSet | None) -> OrderSet:
    if orders is None:
        raise PolicySpecError(f"policy {kind!r} needs the order set in use (resolve(spec, orders)) to check its"
                              f" networks against it")
    return orders


def learned_policy(agent: AgentId, framework: str, orders_name: str, state_dict: Mapping[str, Any], greedy: bool,
                   source: PolicySource) -> LearnedPolicy:
    """One agent's policy from its actor's state_dict (e.g. a trainer's current weights, without a checkpoint);
    JointPolicy(tuple(learned_policy(a, …) for a in AgentId)) makes the joint policy."""
    policy_id = learned_policy_id(framework, orders_name, weights_sha256(state_dict), greedy)
    return LearnedPolicy(agent, MaskedActor(state_dict), policy_id, greedy, source)


def _factory(framework: str, orders_name: str, actors: Mapping[str, Mapping[str, Any]], greedy: bool,
             source: PolicySource) -> AgentFactory:
    """Build each agent's policy once, on first use."""
    built: dict[AgentId, LearnedPolicy] = {}

    def make(agent: AgentId) -> Policy:
        agent = AgentId(agent)
        if agent not in built:
            built[agent] = learned_policy(agent, framework, orders_name, actors[AGENT_NAMES[agent]], greedy, source)
        return built[agent]

    return make


def _checkpoint_factory(kind: str, spec: str, path: Path, greedy: bool, orders: OrderSet) -> AgentFactory:
    checkpoint = read_checkpoint(path)
    check_fits(checkpoint.meta, orders, f"checkpoint {path}")
    return _factory(checkpoint.meta.framework, checkpoint.meta.orders, checkpoint.actors, greedy,
                    PolicySource(spec=spec, path=str(path)))


def _ckpt(argument: str | None, orders: OrderSet | None) -> AgentFactory:
    if not argument:
        raise PolicySpecError("ckpt needs a checkpoint or run directory: ckpt:PATH[@best|@iter=N][:greedy]")
    text, greedy = split_greedy(argument)
    return _checkpoint_factory("ckpt", f"ckpt:{argument}", resolve_checkpoint(text), greedy,
                               needs_orders("ckpt", orders))


def bundled_checkpoint(framework: str, orders: OrderSet) -> Path:
    """The bundled checkpoint of a framework for an order set, with an error when none is bundled."""
    path = BUNDLED_DIR / f"{framework}_{orders.name}"
    if not path.is_dir():
        present = sorted(entry.name for entry in BUNDLED_DIR.iterdir() if entry.is_dir()) if BUNDLED_DIR.is_dir() else []
        raise PolicySpecError(f"no {framework} policy is bundled for the order set {orders.name} (looked for {path};"
                              f" bundled: {', '.join(present) or 'none yet'}); train one with scripts/train.sh and"
                              f" use ckpt:RUN")
    return path


def _bundled(framework: str) -> Callable[[str | None, OrderSet | None], AgentFactory]:
    def build(argument: str | None, orders: OrderSet | None) -> AgentFactory:
        if argument not in (None, GREEDY_SUFFIX[1:]):
            raise PolicySpecError(f"policy {framework!r} takes only the suffix :greedy, got {framework}:{argument}")
        orders = needs_orders(framework, orders)
        spec = framework if argument is None else f"{framework}:{argument}"
        return _checkpoint_factory(framework, spec, bundled_checkpoint(framework, orders), argument is not None,
                                   orders)

    return build


def authors_model_file(name: str) -> str:
    """The authors' file of one agent's network: model_<AGENT>.pt."""
    return f"model_{name}.pt"


def authors_actor_files(directory: Path) -> dict[str, Path]:
    """Agent name → the authors' file holding its actor: DIR/model_<AGENT>.pt, else the latest
    model_<AGENT>_rs<S>_ts<T>_ep<N>.pt of one training log in DIR."""
    if not directory.is_dir():
        raise CheckpointError(f"authors:{directory}: not a directory")
    plain = {name: directory / authors_model_file(name) for name in AGENT_NAMES}
    if all(path.is_file() for path in plain.values()):
        return plain
    logs: dict[tuple[int, int], dict[str, dict[int, Path]]] = {}
    for entry in directory.iterdir():
        if (match := _AUTHORS_LOG_FILE.fullmatch(entry.name)) is not None:
            name, rs, ts, episode = match.group(1), int(match.group(2)), int(match.group(3)), int(match.group(4))
            logs.setdefault((rs, ts), {}).setdefault(name, {})[episode] = entry
    if not logs:
        present = [name for name, path in plain.items() if path.is_file()]
        raise CheckpointError(f"authors:{directory}: expected model_FR.pt, model_PC.pt, model_PR1.pt and model_PR2.pt"
                              f" (found {', '.join(map(authors_model_file, present)) or 'none'}) or the"
                              f" model_<AGENT>_rs<S>_ts<T>_ep<N>.pt files of a training log")
    if len(logs) > 1:
        raise CheckpointError(f"authors:{directory}: files of several training logs (rs, ts) = {sorted(logs)}; put one"
                              f" log's files in the directory")
    (rs, ts), files = next(iter(logs.items()))
    common = set.intersection(*(set(files.get(name, {})) for name in AGENT_NAMES))
    if not common:
        raise CheckpointError(f"authors:{directory}: no episode N with model_<AGENT>_rs{rs}_ts{ts}_epN.pt for all of"
                              f" {', '.join(AGENT_NAMES)}")
    latest = max(common)
    return {name: files[name][latest] for name in AGENT_NAMES}


def _authors_state_dict(path: Path) -> dict[str, Any]:
    """The state_dict of one of the authors' files, read without torch — unless torch before 1.6 wrote it."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise CheckpointError(f"{path}: cannot be read: {error.strerror}") from None
    if not is_legacy_torch_file(data):
        return read_state_dict(path, data)
    import torch  # deferred: only files in torch's old format need it

    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for a damaged or foreign file
        raise CheckpointError(f"{path}: not a weights-only PyTorch file ({type(error).__name__}: {error})") from None
    if not isinstance(loaded, Mapping) or not all(isinstance(value, torch.Tensor) for value in loaded.values()):
        raise CheckpointError(f"{path}: expected a state_dict (parameter name → tensor), got {type(loaded).__name__}")
    return {key: value.numpy() for key, value in loaded.items()}


def _authors_actors(directory: Path, orders: OrderSet) -> dict[str, dict[str, Any]]:
    """Each agent's actor.* parameters (as float32) from the authors' files, checked against the order set's sizes."""
    dims = CheckpointDims.of(orders)
    actors = {}
    for agent, (name, path) in enumerate(authors_actor_files(directory).items()):
        loaded = _authors_state_dict(path)
        if any(key not in loaded for key in actor_keys()):
            raise CheckpointError(f"{path}: expected an Actor or ActorCritic state_dict with {list(actor_keys())},"
                                  f" got {list(loaded)}")
        actor = {key: as_float32(loaded[key]) for key in actor_keys()}
        n_in, n_out = actor["actor.0.weight"].shape[1], actor["actor.4.weight"].shape[0]
        if (n_in, n_out) != (dims.actor_input[agent], dims.n_actions[agent]):
            raise CheckpointError(f"{path}: the actor maps {n_in} inputs to {n_out} actions, but {name} on the order set"
                                  f" {orders.name} has {dims.actor_input[agent]} inputs and {dims.n_actions[agent]}"
                                  f" actions")
        actors[name] = actor
    return actors


def _authors(argument: str | None, orders: OrderSet | None) -> AgentFactory:
    if not argument:
        raise PolicySpecError("authors needs the directory of the authors' model files: authors:DIR[:greedy]")
    text, greedy = split_greedy(argument)
    orders = needs_orders("authors", orders)
    directory = Path(text)
    return _factory(AUTHORS_FRAMEWORK, orders.name, _authors_actors(directory, orders), greedy,
                    PolicySource(spec=f"authors:{argument}", path=str(directory)))


LEARNED_KINDS: dict[str, Callable[[str | None, OrderSet | None], AgentFactory]] = {
    "ckpt": _ckpt,
    "authors": _authors,
    **{framework: _bundled(framework) for framework in FRAMEWORKS},
}
"""The registry's learned kinds (aope_agents.policies.registry)."""

"""The checkpoint format: one directory per checkpoint, and a run's checkpoints (AOPE_SPEC.md §16.1).

    CKPT/actor_FR.pt actor_PC.pt actor_PR1.pt actor_PR2.pt   state_dict of each agent's Actor: actor.0.weight,
                                                            actor.0.bias, actor.2.*, actor.4.* (float32)
    CKPT/critic.pt                                          CDSC's shared critic (critic.0/2/4.*), or
    CKPT/critic_FR.pt … critic_PR2.pt                       one critic per agent (cdic, ilgr, illr)
    CKPT/meta.json                                          CheckpointMeta
    CKPT/<extra>                                            files of the trainer's own (e.g. trainer_state.pt)

A run directory keeps RUN/checkpoints/iter_NNNNNN/ (the trainer's periodic ones), RUN/checkpoints/latest/
and RUN/checkpoints/best/; every one is a full checkpoint directory, written into a temporary directory and
renamed into place (an existing one is swapped out in one rename). Weights are read without torch, into numpy
arrays (aope_agents.learned.torch_file: only tensors and dicts, nothing else a pickle could ask for), and checked
against meta.json, naming file and key: an agent process that acts with a checkpoint never imports torch. torch
is imported only to write a checkpoint and to read the trainer's extra files (the trainer has it anyway).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import datetime
import hashlib
import json
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.learned.frameworks import FRAMEWORKS, SHARED_CRITIC, framework_spec
from aope_agents.learned.mlp import as_float32
from aope_agents.learned.torch_file import TorchFileError, read_tensors
from aope_agents.policies.errors import PolicyError
from aope_interfaces_py.agents import AGENT_NAMES
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.simulator import Dimensions

__all__ = [
    "FRAMEWORKS",
    "FORMAT_VERSION",
    "META_FILE",
    "SHARED_CRITIC",
    "Checkpoint",
    "CheckpointDims",
    "CheckpointError",
    "CheckpointMeta",
    "RunCheckpoints",
    "StateDict",
    "actor_keys",
    "check_fits",
    "critic_keys",
    "read_checkpoint",
    "read_state_dict",
    "resolve_checkpoint",
    "shared_critic",
    "weights_sha256",
    "write_checkpoint",
]

StateDict = Mapping[str, Any]
"""Parameter name → torch.Tensor or numpy array (read_checkpoint gives numpy arrays)."""

FORMAT_VERSION = 1
META_FILE = "meta.json"

_LAYERS = (0, 2, 4)
"""Indices of the Linear layers in the authors' nn.Sequential (tanh at 1 and 3)."""

_CHECKPOINTS_DIR = "checkpoints"
_LATEST, _BEST = "latest", "best"
_ITERATION_DIR = re.compile(r"iter_(\d{6,})")


class CheckpointError(PolicyError, ValueError):
    """A checkpoint that is missing, malformed or made for other order data (the message names file and key)."""


def actor_keys() -> tuple[str, ...]:
    """The Actor state_dict's keys in module order."""
    return tuple(f"actor.{layer}.{name}" for layer in _LAYERS for name in ("weight", "bias"))


def critic_keys() -> tuple[str, ...]:
    return tuple(f"critic.{layer}.{name}" for layer in _LAYERS for name in ("weight", "bias"))


def shared_critic(framework: str) -> bool:
    """Whether the framework trains one critic for all agents (SHARED_CRITIC) rather than one per agent."""
    return framework_spec(framework).shared_critic


@dataclass(frozen=True)
class CheckpointDims:
    """The sizes of an order set's networks (§14), per agent in FR, PC, PR1, PR2 order."""

    actor_input: tuple[int, int, int, int]
    """obs ++ mask ++ time"""
    n_actions: tuple[int, int, int, int]
    global_state: int
    """the CDSC/CDIC critic input (§14.5)"""

    @classmethod
    def of(cls, orders: OrderSet) -> CheckpointDims:
        dims = Dimensions(orders)
        return cls(tuple(dims.actor_input), tuple(dims.n_actions), dims.global_state)  # type: ignore[arg-type]

    def critic_input(self, framework: str, agent: int) -> int:
        """§16.3: the global state or the agent's own actor input, as the framework's table entry says."""
        return self.global_state if framework_spec(framework).critic_on_global_state else self.actor_input[agent]


@dataclass(frozen=True)
class CheckpointMeta:
    """meta.json. write_checkpoint fills weights_sha256 and created."""

    framework: str
    """one of FRAMEWORKS"""
    orders: str
    """name of the order set the networks were trained on"""
    orders_sha256: str
    t_ofs: float
    """ksec of the §15.2 terminal reward"""
    dims: CheckpointDims
    hidden: int
    """width of both hidden layers (128 in §16.1)"""
    hyper_parameters: dict[str, Any]
    """the trainer's resolved config"""
    iteration: int
    seed: int
    code_revision: str
    weights_sha256: dict[str, str] = field(default_factory=dict)
    """agent name → weights_sha256 of its actor"""
    created: str = ""
    """UTC time of writing, ISO 8601"""
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if self.framework not in FRAMEWORKS:
            raise CheckpointError(f"checkpoint framework must be one of {', '.join(FRAMEWORKS)}, got {self.framework!r}")
        if self.hidden < 1 or self.iteration < 0:
            raise CheckpointError(f"checkpoint hidden must be >= 1 and iteration >= 0, got {self.hidden} and"
                                  f" {self.iteration}")

    @classmethod
    def for_orders(cls, framework: str, orders: OrderSet, *, hyper_parameters: dict[str, Any], iteration: int,
                   seed: int, code_revision: str, hidden: int = 128) -> CheckpointMeta:
        return cls(framework=framework, orders=orders.name, orders_sha256=orders.sha256, t_ofs=orders.t_ofs,
                   dims=CheckpointDims.of(orders), hidden=hidden, hyper_parameters=dict(hyper_parameters),
                   iteration=iteration, seed=seed, code_revision=code_revision)

    @classmethod
    def from_json(cls, path: Path, text: str) -> CheckpointMeta:
        """The meta of `text`, the content of the file `path` (named in errors)."""
        try:
            data = json.loads(text)
            if data.get("format_version") != FORMAT_VERSION:
                raise CheckpointError(f"{path}: format_version {data.get('format_version')!r}, this code reads"
                                      f" {FORMAT_VERSION}")
            data["dims"] = CheckpointDims(**{key: value if key == "global_state" else tuple(value)
                                             for key, value in data["dims"].items()})
            return cls(**data)
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as error:
            raise CheckpointError(f"{path}: not a checkpoint meta.json ({type(error).__name__}: {error})") from None

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1) + "\n"


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint as read: its metadata and its state_dicts (numpy float32 arrays)."""

    path: Path
    meta: CheckpointMeta
    actors: dict[str, dict[str, Any]]
    """agent name → Actor state_dict"""
    critics: dict[str, dict[str, Any]]
    """SHARED_CRITIC (CDSC) or agent name → Critic state_dict"""
    extra_files: tuple[str, ...]
    """names of the trainer's extra files in the directory"""

    def load_extra(self, name: str, weights_only: bool = True) -> Any:
        if name not in self.extra_files:
            raise CheckpointError(f"{self.path}: no extra file {name!r} (it has {', '.join(self.extra_files) or 'none'})")
        return _torch().load(self.path / name, weights_only=weights_only)


def _torch() -> Any:
    import torch  # deferred: only checkpoint files need it

    return torch


def weights_sha256(state_dict: StateDict) -> str:
    """sha256 of the parameters' float32 bytes (C order, little endian), one after another in key order."""
    digest = hashlib.sha256()
    for value in state_dict.values():
        digest.update(as_float32(value).astype("<f4", copy=False).tobytes())
    return digest.hexdigest()


def _expected_shapes(meta: CheckpointMeta, prefix: str, n_in: int, n_out: int) -> dict[str, tuple[int, ...]]:
    sizes = [(meta.hidden, n_in), (meta.hidden, meta.hidden), (n_out, meta.hidden)]
    shapes: dict[str, tuple[int, ...]] = {}
    for layer, (rows, columns) in zip(_LAYERS, sizes, strict=True):
        shapes[f"{prefix}.{layer}.weight"] = (rows, columns)
        shapes[f"{prefix}.{layer}.bias"] = (rows,)
    return shapes


def _check_state_dict(where: Path | str, state_dict: StateDict, expected: dict[str, tuple[int, ...]]) -> None:
    keys = list(state_dict)
    if keys != list(expected):
        missing = [key for key in expected if key not in state_dict]
        unexpected = [key for key in keys if key not in expected]
        raise CheckpointError(f"{where}: expected the keys {list(expected)} in this order; missing {missing},"
                              f" unexpected {unexpected}" + ("" if missing or unexpected else f", got {keys}"))
    for key, shape in expected.items():
        got = tuple(state_dict[key].shape)
        if got != shape:
            raise CheckpointError(f"{where}: {key} has shape {list(got)}, the metadata needs {list(shape)}")


def _critic_slots(meta: CheckpointMeta) -> dict[str, tuple[str, int]]:
    """Checkpoint.critics key → (file name, input size) the framework needs."""
    if shared_critic(meta.framework):
        return {SHARED_CRITIC: ("critic.pt", meta.dims.global_state)}
    return {name: (f"critic_{name}.pt", meta.dims.critic_input(meta.framework, agent))
            for agent, name in enumerate(AGENT_NAMES)}


def _actor_file(name: str) -> str:
    return f"actor_{name}.pt"


def _exchange(new: Path, old: Path) -> bool:
    """Swap two directory entries in one step (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    renameat2 = getattr(libc, "renameat2", None)
    if renameat2 is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(new), at_fdcwd, os.fsencode(old), rename_exchange) == 0


def _move_into_place(staged: Path, directory: Path) -> None:
    if not directory.exists():
        os.rename(staged, directory)
        return
    if not _exchange(staged, directory):
        # no atomic exchange on this system: move the old one aside first (a reader may miss it for a moment)
        aside = staged.with_name(staged.name + ".old")
        os.rename(directory, aside)
        os.rename(staged, directory)
        staged = aside
    shutil.rmtree(staged)


def write_checkpoint(directory: str | Path, meta: CheckpointMeta, actors: Mapping[str, StateDict],
                     critics: Mapping[str, StateDict], extra: Mapping[str, Any] | None = None) -> CheckpointMeta:
    """Write one checkpoint directory atomically (replacing an existing one); returns the meta as written.

    actors: agent name → Actor state_dict; critics: {SHARED_CRITIC: …} for CDSC, else agent name → Critic
    state_dict; extra: file name → object saved with torch.save (e.g. the trainer's resume state).
    """
    torch = _torch()
    directory = Path(directory)
    if set(actors) != set(AGENT_NAMES):
        raise CheckpointError(f"{directory}: actors must be given for {', '.join(AGENT_NAMES)}, got {sorted(actors)}")
    slots = _critic_slots(meta)
    if set(critics) != set(slots):
        raise CheckpointError(f"{directory}: framework {meta.framework} needs the critics {sorted(slots)},"
                              f" got {sorted(critics)}")
    reserved = {META_FILE, *map(_actor_file, AGENT_NAMES), *(file for file, _ in slots.values())}
    for name in extra or {}:
        if name in reserved or "/" in name or name.startswith("."):
            raise CheckpointError(f"{directory}: extra file name {name!r} is taken or not a plain file name")
    tensors: dict[str, dict[str, Any]] = {}
    for agent, name in enumerate(AGENT_NAMES):
        expected = _expected_shapes(meta, "actor", meta.dims.actor_input[agent], meta.dims.n_actions[agent])
        _check_state_dict(f"{directory} actor {name}", actors[name], expected)
        tensors[_actor_file(name)] = {key: torch.from_numpy(as_float32(actors[name][key])) for key in expected}
    for key, (file, n_in) in slots.items():
        expected = _expected_shapes(meta, "critic", n_in, 1)
        _check_state_dict(f"{directory} critic {key}", critics[key], expected)
        tensors[file] = {name: torch.from_numpy(as_float32(critics[key][name])) for name in expected}
    meta = replace(meta, weights_sha256={name: weights_sha256(tensors[_actor_file(name)]) for name in AGENT_NAMES},
                   created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    directory.parent.mkdir(parents=True, exist_ok=True)
    staged = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        for file, state_dict in tensors.items():
            torch.save(state_dict, staged / file)
        for name, value in (extra or {}).items():
            torch.save(value, staged / name)
        (staged / META_FILE).write_text(meta.to_json(), encoding="utf-8")
        _move_into_place(staged, directory)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    return meta


def read_state_dict(path: Path, data: bytes) -> dict[str, np.ndarray]:
    """The state_dict (parameter name → numpy array, of the dtype stored) in the bytes of the PyTorch file `path`."""
    try:
        loaded = read_tensors(data)
    except TorchFileError as error:
        raise CheckpointError(f"{path}: {error}") from None
    if not isinstance(loaded, Mapping) or not all(isinstance(value, np.ndarray) for value in loaded.values()):
        raise CheckpointError(f"{path}: expected a state_dict (parameter name → tensor), got {type(loaded).__name__}")
    return dict(loaded)


def _state_dict_of(path: Path, data: bytes) -> dict[str, np.ndarray]:
    """The state_dict in the bytes of the checkpoint file `path`, checked to be float32 tensors."""
    state_dict = read_state_dict(path, data)
    for key, value in state_dict.items():
        if value.dtype != np.float32:
            raise CheckpointError(f"{path}: {key} is {value.dtype}, expected float32")
    return state_dict


_READ_ATTEMPTS = 10


class _Replaced(Exception):
    """The directory was swapped out (and is being deleted) while it was read."""


class _Directory:
    """A checkpoint's files opened at once through one open directory: all from the same checkpoint even if the
    path is swapped meanwhile (an open file stays readable after the old directory is deleted)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as error:
            raise CheckpointError(f"{path}: cannot open the checkpoint directory: {error.strerror}") from None
        self.files: dict[str, Any] = {}
        try:
            self.names = os.listdir(self.fd)
            for name in self.names:
                if name == META_FILE or name.endswith(".pt") and name.startswith(("actor_", "critic")):
                    self.files[name] = open(name, "rb", opener=self._opener)
        except FileNotFoundError:
            self.close()
            raise _Replaced from None
        except OSError as error:
            self.close()
            raise CheckpointError(f"{path}: cannot read the checkpoint: {error.strerror}") from None

    def _opener(self, name: str, flags: int) -> int:
        return os.open(name, flags, dir_fd=self.fd)

    def close(self) -> None:
        for stream in self.files.values():
            stream.close()
        os.close(self.fd)

    def read(self, name: str) -> bytes:
        if name not in self.files:
            if self._replaced():  # listed after the old directory's deletion began
                raise _Replaced
            raise CheckpointError(f"{self.path / name}: missing (the checkpoint {self.path} is incomplete)")
        return self.files[name].read()

    def _replaced(self) -> bool:
        try:
            return os.stat(self.path).st_ino != os.fstat(self.fd).st_ino
        except OSError:
            return True


def read_checkpoint(path: str | Path) -> Checkpoint:
    """Read and check one checkpoint directory (see resolve_checkpoint for run directories and @best).

    The files are read through one open directory, so a directory replaced meanwhile (a trainer rewriting
    `latest`) never gives a mix of two checkpoints; the read then starts again on the new one."""
    path = Path(path)
    if not (path / META_FILE).is_file():
        raise CheckpointError(f"{path}: not a checkpoint directory (no {META_FILE})")
    for _ in range(_READ_ATTEMPTS):
        try:
            directory = _Directory(path)
            try:
                return _read(directory)
            finally:
                directory.close()
        except _Replaced:
            continue
    raise CheckpointError(f"{path}: replaced {_READ_ATTEMPTS} times while being read")


def _read(directory: _Directory) -> Checkpoint:
    path = directory.path
    meta = CheckpointMeta.from_json(path / META_FILE, directory.read(META_FILE).decode("utf-8"))
    actors = {}
    for agent, name in enumerate(AGENT_NAMES):
        file = path / _actor_file(name)
        state_dict = _state_dict_of(file, directory.read(file.name))
        _check_state_dict(file, state_dict,
                          _expected_shapes(meta, "actor", meta.dims.actor_input[agent], meta.dims.n_actions[agent]))
        digest = weights_sha256(state_dict)
        if meta.weights_sha256.get(name) != digest:
            raise CheckpointError(f"{file}: weights_sha256 {digest[:16]}… differs from {META_FILE}'s"
                                  f" {str(meta.weights_sha256.get(name))[:16]}… (files of two checkpoints mixed?)")
        actors[name] = state_dict
    critics = {}
    for key, (file_name, n_in) in _critic_slots(meta).items():
        state_dict = _state_dict_of(path / file_name, directory.read(file_name))
        _check_state_dict(path / file_name, state_dict, _expected_shapes(meta, "critic", n_in, 1))
        critics[key] = state_dict
    known = {META_FILE, *map(_actor_file, AGENT_NAMES), *(file for file, _ in _critic_slots(meta).values())}
    extra = tuple(sorted(name for name in directory.names if name not in known))
    return Checkpoint(path, meta, actors, critics, extra)


def check_fits(meta: CheckpointMeta, orders: OrderSet, where: str | Path = "checkpoint") -> None:
    """Refuse a checkpoint made for other order data: its orders id or network sizes differ from `orders`."""
    dims = CheckpointDims.of(orders)
    if meta.orders_sha256 == orders.sha256 and meta.dims == dims:
        return

    def describe(name: str, sha256: str, d: CheckpointDims) -> str:
        return (f"{name} (sha256 {sha256[:12]}…, actor inputs {list(d.actor_input)}, actions {list(d.n_actions)},"
                f" global state {d.global_state})")

    raise CheckpointError(f"{where} was trained on {describe(meta.orders, meta.orders_sha256, meta.dims)}, but the"
                          f" order set in use is {describe(orders.name, orders.sha256, dims)}")


def _listing(checkpoints: Path) -> str:
    names = sorted(entry.name for entry in checkpoints.iterdir() if (entry / META_FILE).is_file()) \
        if checkpoints.is_dir() else []
    return ", ".join(names) or "none"


def resolve_checkpoint(text: str) -> Path:
    """A checkpoint directory from CKPT | RUN (its latest) | RUN@best | RUN@iter=N."""
    base, at, selector = text.rpartition("@") if "@" in text else (text, "", "")
    path = Path(base)
    if (path / META_FILE).is_file():
        if at:
            raise CheckpointError(f"{text!r}: @{selector} selects among a run's checkpoints, but {path} is one"
                                  f" checkpoint")
        return path
    checkpoints = path / _CHECKPOINTS_DIR
    if not checkpoints.is_dir():
        what = "does not exist" if not path.exists() else f"holds neither {META_FILE} nor {_CHECKPOINTS_DIR}/"
        raise CheckpointError(f"{text!r}: {path} {what} (expected a checkpoint directory or a run directory)")
    if not at:
        name = _LATEST
    elif selector == _BEST:
        name = _BEST
    elif (match := re.fullmatch(r"iter=(\d+)", selector)) is not None:
        name = f"iter_{int(match.group(1)):06d}"
    else:
        raise CheckpointError(f"{text!r}: unknown selector @{selector}: expected @best or @iter=N")
    chosen = checkpoints / name
    if not (chosen / META_FILE).is_file():
        raise CheckpointError(f"{text!r}: run {path} has no checkpoint {name} (it has: {_listing(checkpoints)})")
    return chosen


class RunCheckpoints:
    """The checkpoints of one training run under RUN/checkpoints/."""

    def __init__(self, run_dir: str | Path) -> None:
        self.directory = Path(run_dir) / _CHECKPOINTS_DIR

    def path(self, kind: str | int) -> Path:
        """'latest', 'best' or an iteration number."""
        if isinstance(kind, int):
            return self.directory / f"iter_{kind:06d}"
        if kind not in (_LATEST, _BEST):
            raise CheckpointError(f"checkpoint kind must be 'latest', 'best' or an iteration, got {kind!r}")
        return self.directory / kind

    def iterations(self) -> list[int]:
        """The periodic checkpoints' iterations, ascending."""
        if not self.directory.is_dir():
            return []
        return sorted(int(match.group(1)) for entry in self.directory.iterdir()
                      if (match := _ITERATION_DIR.fullmatch(entry.name)) and (entry / META_FILE).is_file())

    def save(self, meta: CheckpointMeta, actors: Mapping[str, StateDict], critics: Mapping[str, StateDict],
             extra: Mapping[str, Any] | None = None, best: bool = False, periodic: bool = False,
             latest: bool = True) -> list[Path]:
        """Write `iter_NNNNNN` when `periodic` (the trainer's schedule), `best` and `latest` when asked, in that
        order: a stop between two writes leaves `latest` at an iteration before, whose resume writes them all
        again, so `latest` is never ahead of a promised `iter_NNNNNN`; returns the directories written."""
        kinds: list[str | int] = []
        if periodic:
            kinds.append(meta.iteration)
        if best:
            kinds.append(_BEST)
        if latest:
            kinds.append(_LATEST)
        written = []
        for kind in kinds:
            write_checkpoint(self.path(kind), meta, actors, critics, extra)
            written.append(self.path(kind))
        return written

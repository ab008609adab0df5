"""Export a checkpoint's networks: in the authors' format, so that their scripts load our policies (AOPE_SPEC.md
§16.1), or as a checkpoint of ours without the trainer's resume state (how a policy is bundled).

    scripts/export_policy.sh POLICY --orders LM --format authors --out DIR
    scripts/export_policy.sh ckpt:RUN@best --orders LM --format checkpoint --out aope_agents/learned/bundled/cdsc_LM
    scripts/export_policy.sh cdsc --orders LM --format onnx --out DIR       DIR/FR.onnx … (aope_agents.learned.onnx_file)

POLICY is `ckpt:PATH[@best|@iter=N]` or a bundled framework (`cdsc`, `cdsc-mc`, `cdic`, `ilgr`, `illr`); it is
checked against the order set first. The authors' PPO code saves, for CDSC, the state_dict of each agent's Actor
(DIR/model_FR.pt, model_PC.pt, model_PR1.pt, model_PR2.pt: actor.0.weight … actor.4.bias) and of the shared
Critic (DIR/model_critic.pt: critic.0.weight …); for ILLR, ILGR and CDIC the state_dict of each agent's
ActorCritic (actor.* then critic.* in one model_<AGENT>.pt; CDIC's critic reads the global state). float32.
`authors:DIR` loads the result back. `checkpoint` writes meta.json, the actors and the critics (framework, orders,
iteration, seed and code revision of the source kept; the actors' sha256 and so the policy ids unchanged).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from aope_agents.learned.checkpoint import (
    FRAMEWORKS,
    SHARED_CRITIC,
    Checkpoint,
    CheckpointError,
    check_fits,
    read_checkpoint,
    resolve_checkpoint,
    shared_critic,
    write_checkpoint,
)
from aope_agents.learned.mlp import as_float32
from aope_agents.learned.onnx_file import export_onnx
from aope_agents.learned.policy import AUTHORS_CRITIC_FILE, GREEDY_SUFFIX, authors_model_file, bundled_checkpoint
from aope_agents.policies.errors import PolicyError, PolicySpecError
from aope_interfaces_py.agents import AGENT_NAMES
from aope_interfaces_py.cli import command_main, option
from aope_sim_node.sim.orders import OrderDataError, OrderSet, OrdersConfig

__all__ = ["FORMATS", "ExportConfig", "checkpoint_path", "export_authors", "export_checkpoint", "main"]


@dataclass(frozen=True, kw_only=True)
class ExportConfig(OrdersConfig):
    policy: str = option(help="ckpt:PATH[@best|@iter=N] or a bundled framework (cdsc, cdsc-mc, cdic, ilgr, illr)")
    format: str = option("authors", help="authors: model_<AGENT>.pt (+ model_critic.pt for CDSC) as their code saves;"
                                         " checkpoint: our checkpoint directory without the trainer's state;"
                                         " onnx: <AGENT>.onnx for ONNX Runtime")
    out: str = option(help="directory to write into (created; existing model files or checkpoints are not replaced)")

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")


def checkpoint_path(spec: str, orders: OrderSet) -> Path:
    """The checkpoint directory behind a ckpt: or bundled policy spec."""
    kind, colon, argument = spec.strip().partition(":")
    if kind == "ckpt" and argument and not argument.endswith(GREEDY_SUFFIX):
        return resolve_checkpoint(argument)
    if kind in FRAMEWORKS and not colon:
        return bundled_checkpoint(kind, orders)
    raise PolicySpecError(f"cannot export {spec!r}: expected ckpt:PATH[@best|@iter=N] or one of {', '.join(FRAMEWORKS)}"
                          f" (a :greedy suffix selects how to act, not weights)")


def export_authors(checkpoint: Checkpoint, out: str | Path) -> list[Path]:
    """Write the checkpoint's networks as the authors' files into `out`; returns the files written."""
    import torch  # deferred: only weight files need it

    out = Path(out)
    files: dict[str, dict[str, torch.Tensor]] = {}
    for name in AGENT_NAMES:
        state_dict = dict(checkpoint.actors[name])
        if not shared_critic(checkpoint.meta.framework):
            state_dict |= checkpoint.critics[name]  # ActorCritic: actor.* then critic.*
        files[authors_model_file(name)] = state_dict
    if shared_critic(checkpoint.meta.framework):
        files[AUTHORS_CRITIC_FILE] = dict(checkpoint.critics[SHARED_CRITIC])
    taken = [file for file in files if (out / file).exists()]
    if taken:
        raise CheckpointError(f"{out}: {', '.join(taken)} already exist (export into a new directory)")
    out.mkdir(parents=True, exist_ok=True)
    for file, state_dict in files.items():
        torch.save({key: torch.from_numpy(as_float32(value)) for key, value in state_dict.items()}, out / file)
    return [out / file for file in files]


def export_checkpoint(checkpoint: Checkpoint, out: str | Path) -> list[Path]:
    """Write the checkpoint's meta and networks, not its extra files, as a new checkpoint directory `out`."""
    out = Path(out)
    if out.exists():
        raise CheckpointError(f"{out} already exists (export into a new directory)")
    written = write_checkpoint(out, checkpoint.meta, checkpoint.actors, checkpoint.critics)
    if written.weights_sha256 != checkpoint.meta.weights_sha256:
        raise CheckpointError(f"{out}: the written actors' sha256 differ from {checkpoint.path}'s")
    return sorted(out.iterdir())


_EXPORTERS = {"authors": export_authors, "checkpoint": export_checkpoint, "onnx": export_onnx}
FORMATS = tuple(_EXPORTERS)


def _run(config: ExportConfig, argv: list[str]) -> int:
    orders = config.load_orders()
    path = checkpoint_path(config.policy, orders)
    checkpoint = read_checkpoint(path)
    check_fits(checkpoint.meta, orders, f"checkpoint {path}")
    written = _EXPORTERS[config.format](checkpoint, config.out)
    print(f"{checkpoint.meta.framework} checkpoint {path} (iteration {checkpoint.meta.iteration}) →"
          f" {', '.join(str(file) for file in written)}")
    return 0


_main = command_main(ExportConfig, "export_policy.sh", __doc__, _run, errors=(OrderDataError, PolicyError, ValueError))


def main(argv: list[str] | None = None) -> int:
    """export_policy.sh: a leading POLICY argument is taken as --policy."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-"):
        argv = ["--policy", argv[0], *argv[1:]]
    return _main(argv)


if __name__ == "__main__":
    raise SystemExit(main())

"""PPO hyper-parameters (AOPE_SPEC.md §16.7, the code's values), the frameworks and the named presets.

    config = make_config("cdsc", "paper", lam=0.5)     # the paper's best LM setting
    preset_differences("tiny")                         # [(field, paper value, tiny value), ...] for logs/README

The frameworks (§16.3: `FRAMEWORKS`, `Framework`, `framework_spec`) are aope_agents.learned.frameworks' table, read
here for the update and its λ. Presets: `paper` (the code's values) and
`tiny` (a few episodes and one epoch per iteration, for tests).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from aope_agents.learned.frameworks import FRAMEWORKS, Framework, framework_spec

__all__ = [
    "FRAMEWORKS",
    "PRESETS",
    "Framework",
    "PPOConfig",
    "framework_spec",
    "make_config",
    "preset_differences",
]


@dataclass(frozen=True)
class PPOConfig:
    """Every hyper-parameter of the update and the loop; defaults are the authors' code values (§16.7)."""

    clip: float = 0.2
    """PPO clip ε of the ratio"""
    gamma: float = 0.99
    """discount per ζ ticks"""
    zeta_ticks: float = 800.0
    """ζ: the discount exponent is Δframe / ζ"""
    lam: float = 0.75
    """CDSC's GAE λ (the config default; the paper's best: 0.5 LM, 0.75 HM; 1 = MC, 0 = TD(0))"""
    episodes_per_iteration: int = 64
    """episodes collected with the current policies per iteration (16 workers × 4 rounds)"""
    iterations: int = 5001
    """iterations of a run (the code runs n_episodes + 1 = 5001)"""
    epochs: int = 5
    """passes over the data per update: every actor, and the per-agent critics of ILLR, ILGR and CDIC"""
    critic_epochs: int = 3
    """passes of CDSC's shared critic (Q17: 3 where the paper says 5)"""
    minibatch: int = 64
    """minibatch size; the last partial chunk is dropped when there are more samples (§16.5)"""
    hidden: int = 128
    """width of both tanh hidden layers of every actor and critic"""
    lr_actor: float = 3e-4
    """Adam learning rate of the actors (Q16: the paper lists the two swapped)"""
    lr_critic: float = 1e-3
    """Adam learning rate of the critics"""
    lr_decay: float = 0.8
    """factor applied to both learning rates every lr_decay_every updates"""
    lr_decay_every: int = 250
    """updates (iterations) between two learning-rate decays"""
    adam_beta1: float = 0.9
    """Adam β1 (torch default)"""
    adam_beta2: float = 0.999
    """Adam β2 (torch default)"""
    adam_eps: float = 1e-8
    """Adam ε (torch default)"""
    vf_coef: float = 0.5
    """critic loss = vf_coef · MSE(V, C)"""
    ent_coef: float = 0.0
    """actor loss −= ent_coef · entropy of the masked policy"""
    checkpoint_every: int = 25
    """iterations between two periodic checkpoints (plus one on every new best)"""

    def __post_init__(self) -> None:
        def bad(field: str, expected: str) -> ValueError:
            return ValueError(f"PPOConfig.{field} must be {expected}, got {getattr(self, field)!r}")

        for field in ("episodes_per_iteration", "iterations", "epochs", "critic_epochs", "minibatch", "hidden",
                      "lr_decay_every", "checkpoint_every"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise bad(field, "an integer >= 1")
        for field in ("lr_actor", "lr_critic", "zeta_ticks", "adam_eps", "vf_coef"):
            if not float(getattr(self, field)) > 0:
                raise bad(field, "> 0")
        for field in ("gamma", "lr_decay"):
            if not 0 < float(getattr(self, field)) <= 1:
                raise bad(field, "in (0, 1]")
        for field in ("clip", "adam_beta1", "adam_beta2"):
            if not 0 < float(getattr(self, field)) < 1:
                raise bad(field, "in (0, 1)")
        if not 0 <= float(self.lam) <= 1:
            raise bad("lam", "in [0, 1]")
        if not float(self.ent_coef) >= 0:
            raise bad("ent_coef", ">= 0")

    def lr_factor(self, update: int) -> float:
        """The learning-rate factor of the update with index `update` (0-based): lr_decay^(update // every)."""
        return float(self.lr_decay ** (update // self.lr_decay_every))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PPOConfig:
        """The config of a saved dict (checkpoint metadata), naming unknown fields."""
        unknown = sorted(set(values) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"PPOConfig: unknown field(s) {', '.join(unknown)}")
        return cls(**values)


PRESETS: dict[str, PPOConfig] = {
    "paper": PPOConfig(),
    "tiny": PPOConfig(episodes_per_iteration=4, iterations=3, epochs=1, critic_epochs=1, checkpoint_every=1),
}
"""Named presets; `paper` holds the code's values, the others list their differences (preset_differences)."""


def _preset(name: str) -> PPOConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")
    return PRESETS[name]


def preset_differences(name: str) -> list[tuple[str, Any, Any]]:
    """(field, paper value, preset value) of every field where the preset differs from `paper`."""
    paper, preset = PRESETS["paper"].to_dict(), _preset(name).to_dict()
    return [(field, paper[field], preset[field]) for field in paper if paper[field] != preset[field]]


def make_config(framework: str, preset: str = "paper", lam: float | None = None) -> PPOConfig:
    """The config of a framework and preset, with an optional λ override (CDSC only; cdsc-mc fixes λ = 1)."""
    spec = framework_spec(framework)
    config = _preset(preset)
    if lam is not None and not spec.takes_lam:
        raise ValueError(f"lam applies to cdsc only (framework {framework!r} has no GAE), got lam={lam}")
    if spec.lam is not None:
        if lam is not None and lam != spec.lam:
            raise ValueError(f"{framework} fixes lam = {spec.lam}, got lam={lam} (use cdsc --lam {lam})")
        lam = spec.lam
    return config if lam is None else replace(config, lam=float(lam))

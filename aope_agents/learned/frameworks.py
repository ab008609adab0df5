"""The training frameworks (AOPE_SPEC.md §16.3): the one table of what each of them is.

The checkpoint format (which critics a checkpoint holds, their input sizes), the trainer's config (λ, the
update's branches) and the reward columns read it here. A new framework is one entry below plus its update rule
in aope_trainer.ppo (a new reward key also needs its column in aope_trainer.data.dataset).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FRAMEWORKS", "JOINT_REWARD", "REWARD_KEYS", "SHARED_CRITIC", "TABLE", "Framework", "framework_spec"]

SHARED_CRITIC = "shared"
"""The key of the shared critic (CDSC) among a learner's and a checkpoint's critics; the others are keyed by
agent name."""

JOINT_REWARD = "CDSC"
"""The reward key of the shared critic's joint sequence (R_g at its last decision, §16.4)."""


@dataclass(frozen=True)
class Framework:
    """What distinguishes one framework from the others, in the update and in its checkpoints."""

    name: str
    shared_critic: bool
    """one critic for all agents on the joint sequence, asynchronous GAE (CDSC), else one per agent"""
    critic_on_global_state: bool
    """critic input = the §14.5 global state (CDSC, CDIC), else the agent's own actor input (ILLR, ILGR)"""
    reward: str
    """key of AgentTransitions.rewards (ILLR, ILGR, CDIC), or JOINT_REWARD for the joint sequence's reward"""
    kl_over_minibatches: bool
    """approx-KL averaged over minibatches (CDSC, CDIC) rather than from the last one (ILLR, ILGR) (§16.5)"""
    lam: float | None = None
    """fixed GAE λ (cdsc-mc: 1), else the config's"""

    @property
    def takes_lam(self) -> bool:
        """Whether the config's GAE λ applies (the shared critic's GAE; the others use Monte-Carlo returns)."""
        return self.shared_critic


TABLE: tuple[Framework, ...] = (
    Framework("cdsc", True, True, JOINT_REWARD, True),
    Framework("cdsc-mc", True, True, JOINT_REWARD, True, lam=1.0),  # CDSC with λ = 1 (§16.4, Q18)
    Framework("cdic", False, True, "CDIC", True),
    Framework("ilgr", False, False, "ILGR", False),
    Framework("illr", False, False, "ILLR", False),
)

FRAMEWORKS = tuple(spec.name for spec in TABLE)
"""The frameworks' names, in the table's order."""

REWARD_KEYS = tuple(dict.fromkeys(spec.reward for spec in TABLE))
"""The rewards the frameworks train on, each once, in the table's order."""

_BY_NAME = {spec.name: spec for spec in TABLE}


def framework_spec(name: str) -> Framework:
    """The framework of a name, with an error listing the valid ones."""
    if name not in _BY_NAME:
        raise ValueError(f"unknown framework {name!r}: expected one of {', '.join(FRAMEWORKS)}")
    return _BY_NAME[name]

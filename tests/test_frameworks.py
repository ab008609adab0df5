"""The framework table (aope_agents/learned/frameworks.py) is the one source of what a framework is: the
checkpoint format, the PPO config, the learner and the README all agree with it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from aope_agents.learned.checkpoint import CheckpointDims, CheckpointMeta, read_checkpoint, shared_critic
from aope_agents.learned.frameworks import FRAMEWORKS, JOINT_REWARD, SHARED_CRITIC, TABLE, framework_spec
from aope_interfaces_py.agents import AGENT_NAMES
from aope_sim_node.sim.simulator import Dimensions
from aope_trainer.ppo import config
from aope_trainer.ppo.learner import Learner
from aope_trainer.train.run import TrainConfig
from learned_support import make_checkpoint

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.mark.parametrize("spec", TABLE, ids=lambda spec: spec.name)
def test_each_entry_round_trips_through_checkpoint_and_config(tmp_path: Path, lm, spec) -> None:
    written = make_checkpoint(tmp_path / "c", lm, spec.name)
    checkpoint = read_checkpoint(tmp_path / "c")
    assert checkpoint.meta == written and checkpoint.meta.framework == spec.name
    assert shared_critic(spec.name) == spec.shared_critic
    assert set(checkpoint.critics) == ({SHARED_CRITIC} if spec.shared_critic else set(AGENT_NAMES))
    dims = CheckpointDims.of(lm)
    for agent, name in enumerate(AGENT_NAMES):
        expected = dims.global_state if spec.critic_on_global_state else dims.actor_input[agent]
        assert dims.critic_input(spec.name, agent) == expected
    assert config.framework_spec(spec.name) is spec
    assert config.make_config(spec.name, "tiny").lam == (spec.lam if spec.lam is not None else config.PPOConfig().lam)
    learner = Learner(spec.name, Dimensions(lm), config.make_config(spec.name, "tiny"), seed=0)
    assert set(learner.critic_state_dicts()) == set(checkpoint.critics)


def test_lam_is_refused_by_the_table_entry_alone() -> None:
    for spec in TABLE:
        fits = spec.takes_lam and spec.lam in (None, 0.5)
        if fits:
            config.make_config(spec.name, "tiny", lam=0.5)
        else:
            with pytest.raises(ValueError, match="lam"):
                config.make_config(spec.name, "tiny", lam=0.5)
        if not spec.takes_lam:
            with pytest.raises(ValueError, match="--lam applies"):
                TrainConfig(framework=spec.name, orders="LM", iterations=0, out="unused", lam=0.5)


def test_names_and_rewards_come_from_the_table(lm) -> None:
    assert FRAMEWORKS == tuple(spec.name for spec in TABLE) == config.FRAMEWORKS
    with pytest.raises(ValueError, match="expected one of " + ", ".join(FRAMEWORKS)):
        framework_spec("cdsc-td")
    with pytest.raises(ValueError, match="must be one of"):
        CheckpointMeta.for_orders("cdsc-td", lm, hyper_parameters={}, iteration=0, seed=0, code_revision="")
    assert all(spec.reward == JOINT_REWARD for spec in TABLE if spec.shared_critic)


def test_readme_lists_the_tables_frameworks() -> None:
    """The bundled-policy row of the README's policy-spec table names every framework, in the table's order."""
    row = next(line for line in README.read_text(encoding="utf-8").splitlines()
               if line.startswith("| `cdsc`") and "bundled" in line)
    assert tuple(re.findall(r"`([a-z-]+)`", row.split("|")[1])) == FRAMEWORKS

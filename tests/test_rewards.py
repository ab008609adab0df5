"""The §15 rewards against hand checks (the §15.2 table, the ILLR quirks of §15.3)."""

from __future__ import annotations

import numpy as np
import pytest

from aope_interfaces_py.agents import AgentId
from aope_trainer.data.rewards import episodes_illr_rewards, global_rewards, illr_rewards, reward_scale, terminal_reward


@pytest.mark.parametrize(
    ("makespan_s", "t_ofs", "expected"),
    [(2834, 6.6, 400.2), (2885, 6.6, 379.1), (3273, 6.6, 242.9), (5385, 6.6, 2.36),
     (2638, 6.4, 398.5), (3600, 6.4, 121.0), (5228, 6.4, 1.78)],
)
def test_terminal_reward_matches_the_spec_table(makespan_s: int, t_ofs: float, expected: float) -> None:
    # the table rounds the makespan and R_g, so agree to 0.1 % (or 0.01)
    assert terminal_reward(makespan_s * 10, t_ofs) == pytest.approx(expected, rel=1e-3, abs=0.01)


def test_terminal_reward_beyond_t_ofs_takes_the_negative_branch() -> None:
    # d = 6.6 - 7.6 = -1 → -2·1 - 2
    assert terminal_reward(76_000, 6.6) == pytest.approx(-4.0)
    assert terminal_reward(66_000, 6.6) == pytest.approx(-2.0)


def test_illr_fr_keeps_the_reset_time_and_zero_physical_time() -> None:
    frames = np.array([0, 1, 2, 3, 400, 900])
    rewards = illr_rewards(AgentId.FR, frames, t_end=1200)
    # reset decisions 0..2: (i - 0)/10; decision 3 and later: (3 - t_next)/10; last: (3 - T_end)/10
    np.testing.assert_allclose(rewards, [0.0, 0.1, 0.2, -39.7, -89.7, -119.7])


def test_illr_other_agents_get_minus_elapsed_seconds() -> None:
    rewards = illr_rewards(AgentId.PR1, np.array([10, 10, 40, 100]), t_end=250)
    np.testing.assert_allclose(rewards, [0.0, -3.0, -6.0, -15.0])


def test_illr_rejects_frames_out_of_order() -> None:
    with pytest.raises(ValueError, match="non-decreasing"):
        illr_rewards(AgentId.PC, np.array([5, 4]), t_end=10)


@pytest.mark.parametrize("agent", [AgentId.FR, AgentId.PC])
def test_illr_of_several_episodes_restarts_at_each_episode(agent: AgentId) -> None:
    # episodes of 6, 0, 2 and 5 decisions: frames fall back at each new episode, FR's reset rule restarts there
    episodes = [np.array([0, 1, 2, 3, 400, 900]), np.array([], np.int64), np.array([0, 1]), np.array([0, 1, 2, 3, 50])]
    t_ends = np.array([1200, 30, 40, 80])
    pooled = episodes_illr_rewards(agent, np.concatenate(episodes), np.array([len(e) for e in episodes]), t_ends)
    expected = np.concatenate([illr_rewards(agent, frames, t_end) for frames, t_end in zip(episodes, t_ends)])
    np.testing.assert_array_equal(pooled, expected)
    with pytest.raises(ValueError, match=r"non-decreasing.*episode index 1 of 2"):
        episodes_illr_rewards(agent, np.array([0, 5, 7, 6]), np.array([2, 2]), np.array([10, 10]))


def test_global_rewards_and_scale() -> None:
    np.testing.assert_array_equal(global_rewards(3, 400.0), [0.0, 0.0, 400.0])
    assert global_rewards(0, 1.0).size == 0
    # §19.5: raw rewards [0, 0, 0, 400] of 4 decisions scale to [0, 0, 0, 10000]
    np.testing.assert_allclose(global_rewards(4, 400.0) * reward_scale(4), [0, 0, 0, 10000])
    with pytest.raises(ValueError, match="n >= 1"):
        reward_scale(0)

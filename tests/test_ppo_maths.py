"""The PPO maths against the §19.5 vectors (a data file), the §16.5 minibatch rule and the §15.4 scaling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aope_trainer.ppo.maths import (
    async_gae,
    async_gae_segments,
    explained_variance,
    mc_returns,
    mc_returns_segments,
    minibatch_indices,
    scaled_rewards,
)

VECTORS = json.loads((Path(__file__).parent / "data" / "learning_maths_vectors.json").read_text())
TOL = VECTORS["tolerance"]


@pytest.mark.parametrize("lam", ["0.75", "1", "0"])
def test_async_gae_matches_the_spec_vectors(lam: str) -> None:
    case = VECTORS["cdsc_gae"]
    returns, advantages = async_gae(np.array(case["frames"]), np.array(case["values"], float), case["r_g"], float(lam))
    np.testing.assert_allclose(returns, case["returns"], rtol=0, atol=TOL)
    np.testing.assert_allclose(advantages, case["advantages"][lam], rtol=0, atol=TOL)


def test_mc_returns_match_the_spec_vectors_after_scaling() -> None:
    case = VECTORS["per_agent_mc"]
    rewards = scaled_rewards(np.array(case["raw_rewards"], float), np.array([len(case["raw_rewards"])]))
    np.testing.assert_allclose(rewards, case["scaled_rewards"], rtol=0, atol=TOL)
    returns, advantages = mc_returns(np.array(case["frames"]), rewards, np.array(case["values"], float))
    np.testing.assert_allclose(returns, case["returns"], rtol=0, atol=TOL)
    np.testing.assert_allclose(advantages, case["advantages"], rtol=0, atol=TOL)


def test_segments_equal_one_call_per_segment() -> None:
    rng = np.random.default_rng(3)
    counts = np.array([5, 0, 1, 9, 3])
    frames = np.concatenate([np.sort(rng.integers(0, 3000, n)) for n in counts])
    values = rng.normal(size=counts.sum())
    rewards = rng.normal(size=counts.sum())
    bounds = np.concatenate([[0], np.cumsum(counts)])
    returns, advantages = mc_returns_segments(frames, rewards, values, counts)
    gae_returns, gae_advantages = async_gae_segments(frames, values, rewards, counts, lam=0.6)
    for a, b in zip(bounds[:-1], bounds[1:]):
        one = mc_returns(frames[a:b], rewards[a:b], values[a:b])
        np.testing.assert_allclose(returns[a:b], one[0], rtol=1e-12)
        np.testing.assert_allclose(advantages[a:b], one[1], rtol=1e-12)
        if b > a:  # with R_g as the only reward, the segment version is async_gae
            only_last = np.zeros(b - a)
            only_last[-1] = rewards[b - 1]
            expected = async_gae(frames[a:b], values[a:b], rewards[b - 1], lam=0.6)
            got = async_gae_segments(frames[a:b], values[a:b], only_last, np.array([b - a]), lam=0.6)
            np.testing.assert_allclose(got[0], expected[0], rtol=1e-12)
            np.testing.assert_allclose(got[1], expected[1], rtol=1e-12)
    # a segment boundary cuts the recursion: the next segment's values and rewards do not leak back
    assert returns[bounds[1] - 1] == rewards[bounds[1] - 1]
    assert gae_advantages[bounds[1] - 1] == pytest.approx(rewards[bounds[1] - 1] - values[bounds[1] - 1])
    assert gae_returns.shape == gae_advantages.shape == (counts.sum(),)


def test_segment_counts_must_cover_the_entries() -> None:
    with pytest.raises(ValueError, match="add up to the 3 entries"):
        mc_returns_segments(np.arange(3), np.zeros(3), np.zeros(3), np.array([1, 1]))


def test_scaling_is_per_segment() -> None:
    np.testing.assert_allclose(scaled_rewards(np.ones(6), np.array([2, 0, 4])), [50, 50, 25, 25, 25, 25])


@pytest.mark.parametrize(("n", "sizes"), [(200, [64, 64, 64]), (128, [64, 64]), (64, [64]), (10, [10]), (0, [])])
def test_minibatches_shuffle_and_drop_the_last_partial_chunk(n: int, sizes: list[int]) -> None:
    batches = minibatch_indices(n, 64, np.random.default_rng(1))
    assert [len(b) for b in batches] == sizes
    used = np.concatenate(batches) if batches else np.array([], int)
    assert len(set(used.tolist())) == used.size and used.size == sum(sizes)
    if n > 1:  # shuffled, and the same generator state gives the same shuffle
        assert not np.array_equal(used, np.arange(used.size))
        np.testing.assert_array_equal(used, np.concatenate(minibatch_indices(n, 64, np.random.default_rng(1))))


def test_explained_variance() -> None:
    targets = np.array([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(targets, targets) == 1.0
    assert explained_variance(targets, np.full(4, targets.mean())) == pytest.approx(0.0)
    assert np.isnan(explained_variance(np.ones(3), np.zeros(3)))

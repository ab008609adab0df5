"""The learning maths of AOPE_SPEC.md §15.4, §16.3–16.5 as pure numpy functions (numpy in, numpy out).

  function                 spec    what
  mc_returns               §16.3   one agent's decisions: C_n = r_n, C_k = r_k + γ^((f_{k+1} − f_k)/ζ) C_{k+1},
                                   A_k = C_k − V_k (rewards already scaled by 100/n_i)
  async_gae                §16.4   one episode's joint sequence, e_k = (F_{k+1} − F_k)/ζ: C_N = R_g,
                                   C_k = γ^e_k C_{k+1}; δ_N = R_g − V_N, δ_k = γ^e_k V_{k+1} − V_k;
                                   A_N = δ_N, A_k = δ_k + (γλ)^e_k A_{k+1} (before the actors' × 100/N);
                                   decisions in one tick have e_k = 0, a factor of 1 (also for λ = 0)
  mc_returns_segments      §16.3   mc_returns of consecutive segments (episodes) at once
  async_gae_segments       §16.4   async_gae of consecutive episodes, rewards given per decision
  scaled_rewards           §15.4   every reward of a segment × 100/n (n = the segment's decisions)
  minibatch_indices        §16.5   one epoch: shuffle, chunks of `size`, the last partial chunk dropped when
                                   n > size, one chunk of all when n <= size
  explained_variance       §16.5   1 − Var(C − V)/Var(C) (NaN when Var(C) = 0)

Segments are given as counts: counts[i] consecutive entries belong to segment i. The §19.5 vectors test them
(tests/data/learning_maths_vectors.json).
"""

from __future__ import annotations

import numpy as np

from aope_trainer.data.rewards import global_rewards, reward_scale

__all__ = [
    "async_gae",
    "async_gae_segments",
    "explained_variance",
    "mc_returns",
    "mc_returns_segments",
    "minibatch_indices",
    "scaled_rewards",
]


def _segment_layout(counts: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(segment, position within the segment) of each of the n entries."""
    counts = np.asarray(counts, dtype=np.int64)
    if counts.ndim != 1 or (counts < 0).any() or counts.sum() != n:
        raise ValueError(f"segment counts must be >= 0 and add up to the {n} entries, got {counts.tolist()}")
    segment = np.repeat(np.arange(counts.size), counts)
    return segment, np.arange(n) - (np.cumsum(counts) - counts)[segment]


def _backward(x: np.ndarray, decay: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """y_last = x_last, y_k = x_k + decay_k · y_{k+1} within each segment (decay of a segment's last entry unused);
    one vectorised step per position over all segments."""
    segment, position = _segment_layout(counts, x.size)
    if x.size == 0:
        return np.zeros(0)
    length = int(np.max(counts))
    # [position, segment]: padding entries (x = 0, decay = 0) leave the sum at 0 until a segment's last entry
    xs = np.zeros((length, len(counts)))
    ds = np.zeros((length, len(counts)))
    xs[position, segment] = x
    ds[position, segment] = decay
    ys = np.empty_like(xs)
    acc = np.zeros(len(counts))
    for j in range(length - 1, -1, -1):
        acc = xs[j] + ds[j] * acc
        ys[j] = acc
    return ys[position, segment]


def _gaps(frames: np.ndarray, zeta: float) -> np.ndarray:
    """(f_{k+1} − f_k)/ζ, 0 for the last entry (its decay is unused)."""
    gaps = np.zeros(frames.size)
    gaps[:-1] = np.diff(frames.astype(np.float64)) / zeta
    return gaps


def _vectors(*arrays: np.ndarray) -> list[np.ndarray]:
    out = [np.asarray(a, dtype=np.float64) for a in arrays]
    if any(a.ndim != 1 or a.size != out[0].size for a in out):
        raise ValueError(f"expected 1-d arrays of one length, got shapes {[a.shape for a in out]}")
    return out


def mc_returns_segments(frames: np.ndarray, rewards: np.ndarray, values: np.ndarray, counts: np.ndarray,
                        gamma: float = 0.99, zeta: float = 800.0) -> tuple[np.ndarray, np.ndarray]:
    """(returns C, advantages C − V) of §16.3 per segment (one agent's decisions in each episode)."""
    frames, rewards, values = _vectors(frames, rewards, values)
    returns = _backward(rewards, gamma ** _gaps(frames, zeta), counts)
    return returns, returns - values


def mc_returns(frames: np.ndarray, rewards: np.ndarray, values: np.ndarray, gamma: float = 0.99,
               zeta: float = 800.0) -> tuple[np.ndarray, np.ndarray]:
    """(returns, advantages) of one agent's decisions in one episode (§16.3; rewards already scaled)."""
    return mc_returns_segments(frames, rewards, values, np.array([np.size(frames)]), gamma, zeta)


def async_gae_segments(frames: np.ndarray, values: np.ndarray, rewards: np.ndarray, counts: np.ndarray, lam: float,
                       gamma: float = 0.99, zeta: float = 800.0) -> tuple[np.ndarray, np.ndarray]:
    """(returns, advantages) of §16.4 per episode of a joint sequence; rewards per decision (CDSC: R_g at each
    episode's last, 0 elsewhere): δ_k = r_k + γ^e_k V_{k+1} − V_k, with V_{N+1} = 0."""
    frames, values, rewards = _vectors(frames, values, rewards)
    decay = gamma ** _gaps(frames, zeta)
    _, position = _segment_layout(counts, frames.size)
    last = np.append(position[1:] == 0, True)  # last entry of each segment
    next_values = np.append(values[1:], 0.0)
    next_values[last] = 0.0
    delta = rewards + decay * next_values - values
    returns = _backward(rewards, decay, counts)
    advantages = _backward(delta, (gamma * lam) ** _gaps(frames, zeta), counts)
    return returns, advantages


def async_gae(frames: np.ndarray, values: np.ndarray, r_g: float, lam: float, gamma: float = 0.99,
              zeta: float = 800.0) -> tuple[np.ndarray, np.ndarray]:
    """(returns, advantages) of one episode's joint sequence (§16.4; advantages before the × 100/N)."""
    n = np.size(frames)
    return async_gae_segments(frames, values, global_rewards(n, r_g), np.array([n]), lam, gamma, zeta)


def scaled_rewards(rewards: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """§15.4 for ILLR, ILGR and CDIC: each segment's rewards × 100/n, n = its number of decisions."""
    rewards = np.asarray(rewards, dtype=np.float64)
    segment, _ = _segment_layout(counts, rewards.size)
    scales = np.array([reward_scale(int(n)) if n else 0.0 for n in np.asarray(counts)])
    return rewards * scales[segment]


def minibatch_indices(n: int, size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """One epoch's minibatches of §16.5 over n samples (one permutation drawn from rng, even for n <= size)."""
    if n < 0 or size < 1:
        raise ValueError(f"minibatch_indices needs n >= 0 and size >= 1, got n={n}, size={size}")
    order = rng.permutation(n)
    if n <= size:
        return [order] if n else []
    return [order[i : i + size] for i in range(0, n - size + 1, size)]


def explained_variance(targets: np.ndarray, predictions: np.ndarray) -> float:
    """1 − Var(targets − predictions) / Var(targets); NaN when the targets do not vary."""
    targets, predictions = _vectors(targets, predictions)
    variance = float(np.var(targets))
    return float("nan") if variance == 0 else 1.0 - float(np.var(targets - predictions)) / variance

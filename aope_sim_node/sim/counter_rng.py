"""Counter-based random draws keyed by (episode seed, agent, k, stream): no generator state at all.

A draw depends only on its key, so results do not depend on processes, workers, batching, restarts or the
order of execution. The compiled core implements the same function for its built-in fast path; both are
checked against each other in tests. Mixing: four rounds of the splitmix64 finaliser (Steele et al. 2014).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "agent_key",
    "choose_valid",
    "choose_valid_batch",
    "choose_valid_keyed",
    "counter_hash",
    "counter_hash_batch",
    "counter_hash_keyed",
    "uniform01",
]

_M64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
_MUL1 = 0xBF58476D1CE4E5B9
_MUL2 = 0x94D049BB133111EB


def _mix(z: int) -> int:
    z = (z + _GOLDEN) & _M64
    z = ((z ^ (z >> 30)) * _MUL1) & _M64
    z = ((z ^ (z >> 27)) * _MUL2) & _M64
    return z ^ (z >> 31)


def agent_key(seed: int, agent: int) -> int:
    """The first two rounds of counter_hash, mix(mix(seed) ^ agent): the same for every draw of one agent in one
    episode, so a sampler answering decision after decision may compute it once."""
    return _mix(_mix(seed & _M64) ^ (agent & _M64))


def counter_hash_keyed(key: int, k: int, stream: int = 0) -> int:
    """counter_hash from agent_key(seed, agent): mix(mix(key ^ k) ^ stream)."""
    return _mix(_mix(key ^ (k & _M64)) ^ (stream & _M64))


def counter_hash(seed: int, agent: int, k: int, stream: int = 0) -> int:
    """64-bit hash of the key: mix(mix(mix(mix(seed) ^ agent) ^ k) ^ stream)."""
    return counter_hash_keyed(agent_key(seed, agent), k, stream)


def uniform01(h: int) -> float:
    """The top 53 bits of a hash as a double in [0, 1)."""
    return (h >> 11) * (1.0 / (1 << 53))


def choose_valid_keyed(mask: np.ndarray, key: int, k: int, stream: int = 0) -> tuple[int, int]:
    """choose_valid with the agent_key(seed, agent) computed by the caller."""
    valid = np.asarray(mask).nonzero()[0]
    n = int(valid.size)
    if n == 0:
        raise ValueError(f"no valid action at k={k}: the mask is all zeros")
    h = counter_hash_keyed(key, k, stream)
    return int(valid[((h >> 11) * n) >> 53]), n


def choose_valid(mask: np.ndarray, seed: int, agent: int, k: int, stream: int = 0) -> tuple[int, int]:
    """Uniform choice among the valid actions: (action, number of valid actions).

    The index among the valid actions is floor(u · n) computed exactly in integers: ((h >> 11) · n) >> 53.
    """
    return choose_valid_keyed(mask, agent_key(seed, agent), k, stream)


_GOLDEN_U64, _MUL1_U64, _MUL2_U64 = np.uint64(_GOLDEN), np.uint64(_MUL1), np.uint64(_MUL2)
_SHIFT27, _SHIFT30, _SHIFT31 = np.uint64(27), np.uint64(30), np.uint64(31)


def _mix_batch(z: np.ndarray) -> np.ndarray:
    """_mix on a fresh uint64 array, in place (no temporaries: this is the hot loop of batched sampling)."""
    z += _GOLDEN_U64
    z ^= z >> _SHIFT30
    z *= _MUL1_U64
    z ^= z >> _SHIFT27
    z *= _MUL2_U64
    z ^= z >> _SHIFT31
    return z


def counter_hash_batch(seeds: np.ndarray, agent: int | np.ndarray, ks: np.ndarray, stream: int = 0) -> np.ndarray:
    """counter_hash for arrays of keys (uint64 arithmetic wraps, as in the scalar version)."""
    with np.errstate(over="ignore"):
        h = _mix_batch(np.asarray(seeds).astype(np.uint64))
        h = _mix_batch(h ^ np.asarray(agent).astype(np.uint64))
        h = _mix_batch(h ^ np.asarray(ks).astype(np.uint64))
        return _mix_batch(h ^ np.uint64(stream))


def choose_valid_batch(
    masks: np.ndarray, seeds: np.ndarray, agent: int | np.ndarray, ks: np.ndarray, stream: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """choose_valid row by row: (actions int64 [N], number of valid actions int64 [N])."""
    valid = np.asarray(masks) != 0
    n_valid = valid.sum(axis=1).astype(np.uint64)
    if np.any(n_valid == 0):
        row = int(np.flatnonzero(n_valid == 0)[0])
        raise ValueError(f"no valid action in batch row {row} (k={int(np.asarray(ks)[row])}): the mask is all zeros")
    h = counter_hash_batch(seeds, agent, ks, stream)
    with np.errstate(over="ignore"):
        index = ((h >> np.uint64(11)) * n_valid) >> np.uint64(53)
    # position of the index-th valid entry in each row
    cumulative = np.cumsum(valid, axis=1)
    actions = (cumulative <= index[:, None].astype(np.int64)).sum(axis=1)
    return actions.astype(np.int64), n_valid.astype(np.int64)

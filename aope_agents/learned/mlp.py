"""Acting with a §16.1 actor and the §16.2 masked, renormalised distribution, from numpy arrays (no torch).

    p = softmax(actor(x)),  q = p ⊙ mask,  π̂ = q / Σq;  sampled: a ~ π̂ and log π̂(a);  greedy: argmax q, log-prob 0

The forward pass runs in the compiled core (aope_sim_node/src/mlp.hpp) in float32, like the PyTorch network the
trainer updates, and gives the same bits for any batch size and thread count: every output is its bias plus the
products added one input after another (no BLAS, whose kernels change the order with the batch shape), without
fused multiply-adds, with a tanh built from IEEE basic operations. So an episode is the same in one process or
many, batched or not, headless or over ROS. One call on a batch of 16 LM rows takes 24–36 µs of CPU on the
project's machine (scripts/bench_learned.sh); the AVX2 build is chosen at load time where the CPU has it.

Sampling draws u from the counter-based generator aope_sim_node.sim.counter_rng keyed by (episode seed, agent,
k) on stream SAMPLING_STREAM — a stream of its own: `random:N` draws on stream N, and no one writes N this large —
and takes the first action in index order whose cumulative π̂ exceeds u (inverse CDF).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from aope_sim_node.sim.compiled import MlpActor

__all__ = ["SAMPLING_STREAM", "MaskedActor", "as_float32"]

SAMPLING_STREAM = 0x4C6561726E6564
"""Stream of learned policies' draws: the ASCII bytes of 'Learned' (random:N uses stream N)."""

_LAYER_PREFIXES = ("actor.0", "actor.2", "actor.4")


class MaskedActor:
    """One agent's actor from its state_dict (actor.0/2/4 weight and bias; torch tensors or numpy arrays)."""

    def __init__(self, state_dict: Mapping[str, object]) -> None:
        arrays = {key: as_float32(value) for key, value in state_dict.items()}
        missing = [f"{prefix}.{name}" for prefix in _LAYER_PREFIXES for name in ("weight", "bias")
                   if f"{prefix}.{name}" not in arrays]
        if missing:
            raise ValueError(f"actor state_dict lacks {missing} (has {sorted(arrays)})")
        self.layers = [(arrays[f"{prefix}.weight"], arrays[f"{prefix}.bias"]) for prefix in _LAYER_PREFIXES]
        self._core = MlpActor(self.layers)

    @property
    def input_dim(self) -> int:
        return self._core.input_dim

    @property
    def n_actions(self) -> int:
        return self._core.n_actions

    def logits(self, x: np.ndarray) -> np.ndarray:
        """float32 [rows, n_actions] of the actor inputs x [rows, input_dim] (rounded to float32 first)."""
        return self._core.logits(x)

    def act(self, x: np.ndarray, masks: np.ndarray, seeds: np.ndarray, agent: int, ks: np.ndarray,
            greedy: bool) -> tuple[np.ndarray, np.ndarray]:
        """(actions int64 [rows], log π̂(a) float64 [rows]; 0 when greedy). ValueError naming the row when a mask
        has no valid action."""
        return self._core.act(x, masks, seeds, agent, ks, SAMPLING_STREAM, greedy)

    def __getstate__(self) -> dict[str, object]:
        # the compiled actor does not pickle: workers rebuild it from the arrays
        return {"layers": self.layers}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.layers = state["layers"]  # type: ignore[assignment]
        self._core = MlpActor(self.layers)


def as_float32(value: object) -> np.ndarray:
    """A parameter (torch tensor or array-like) as a C-contiguous float32 numpy array."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()  # type: ignore[attr-defined]
    return np.ascontiguousarray(value, dtype=np.float32)

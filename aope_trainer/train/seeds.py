"""Episode seeds of training and evaluation, one documented rule each, never overlapping.

Evaluation owns the seeds 1 … 200000 (EVALUATION_SEEDS): the paper-style report evaluates on 1 … 192 and the
training run's periodic evaluation (`--eval-every`, which defines the "best" checkpoint) on the held-out block
SELECTION_SEEDS, so the reported episodes are never those a checkpoint was selected on.

Training seeds are drawn above that range by the counter-based hash of aope_sim_node.sim.counter_rng:

    seed(S, i, j) = 200001 + counter_hash(S, i, j, TRAINING_SEED_STREAM) mod (2^32 − 200001)

for run seed S, iteration i (1-based) and episode j (0-based) of the iteration. A seed depends only on (S, i, j),
so a resumed run, a run with more workers or another collection source draws exactly the same episodes.
"""

from __future__ import annotations

from aope_sim_node.sim.contract import SEED_LIMIT
from aope_sim_node.sim.counter_rng import counter_hash

__all__ = ["EVALUATION_SEEDS", "SELECTION_SEEDS", "TRAINING_SEED_STREAM", "selection_seeds", "training_seeds"]

EVALUATION_SEEDS = range(1, 200_001)
"""reserved for evaluation: no training episode uses them"""
SELECTION_SEEDS = range(100_001, 200_001)
"""the part of EVALUATION_SEEDS used to pick a run's best checkpoint (--eval-every)"""
TRAINING_SEED_STREAM = 0x7EA1
"""the counter_rng stream of training seeds (policy sampling uses other streams)"""


def training_seeds(run_seed: int, iteration: int, n: int) -> list[int]:
    """The n episode seeds of a training iteration (see the module docstring)."""
    if run_seed < 0 or iteration < 1 or n < 1:
        raise ValueError(f"training seeds need run seed >= 0, iteration >= 1 and n >= 1, got {run_seed},"
                         f" {iteration}, {n}")
    base = EVALUATION_SEEDS.stop
    return [base + counter_hash(run_seed, iteration, j, TRAINING_SEED_STREAM) % (SEED_LIMIT - base) for j in range(n)]


def selection_seeds(n: int) -> list[int]:
    """The first n held-out seeds of the periodic evaluation."""
    if not 1 <= n <= len(SELECTION_SEEDS):
        raise ValueError(f"--eval-episodes must be 1..{len(SELECTION_SEEDS)}, got {n}")
    return list(SELECTION_SEEDS[:n])

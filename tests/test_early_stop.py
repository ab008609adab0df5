"""The early stop's rule (aope_trainer.train.early_stop) on made-up evaluation histories, with issue 15's W = 1000,
and --early-stop's checks up front. train.sh's own use of it is in test_train.py."""

from __future__ import annotations

import pytest

from aope_trainer.train.early_stop import plateau
from aope_trainer.train.run import TrainConfig


def _every_25(makespan_at) -> dict[int, float]:
    return {i: makespan_at(i) for i in range(25, 4001, 25)}


def test_a_run_that_gains_less_than_half_a_percent_in_1000_iterations_stops() -> None:
    evaluations = _every_25(lambda i: 3000.0 if i <= 1000 else 2990.0)  # 0.33 % better since 1000
    assert plateau(evaluations, 1975, 1000) is None  # before 2W
    stop = plateau(evaluations, 2000, 1000)
    assert stop is not None and (stop.iteration, stop.best_s, stop.best_before_s) == (2000, 2990.0, 3000.0)
    assert "early stop at iteration 2000" in stop.describe() and "by iteration 1000" in stop.describe()


def test_a_run_still_improving_goes_on_and_the_best_so_far_counts_not_the_last() -> None:
    improving = _every_25(lambda i: 4000.0 - 0.5 * i)  # 2000 → 3000 s: 1000 → 3500 s, 14 % better
    assert plateau(improving, 2000, 1000) is None
    worse_lately = {**_every_25(lambda i: 3000.0), 1500: 2900.0, 2000: 3100.0}  # the best came between
    assert plateau(worse_lately, 2000, 1000) is None  # 2900 is 3.3 % below the best by 1000
    assert plateau(worse_lately, 2500, 1000) is not None  # no gain since the best by 1500
    assert plateau(worse_lately, 2010, 1000) is None  # no evaluation at 2010


def test_the_boundary_is_exactly_half_a_percent() -> None:
    assert plateau({1: 1000.0, 2: 995.0}, 2, 1) is None  # 0.995 · 1000: not above it
    assert plateau({1: 1000.0, 2: 995.5}, 2, 1) is not None


@pytest.mark.parametrize("early_stop, eval_every", [(-1, 25), (1000, 0)])
def test_early_stop_needs_a_window_and_evaluations(early_stop: int, eval_every: int) -> None:
    with pytest.raises(ValueError, match="--early-stop must be >= 0 and needs --eval-every"):
        TrainConfig(framework="cdsc", orders="LM", iterations=1, out="unused", early_stop=early_stop,
                    eval_every=eval_every)

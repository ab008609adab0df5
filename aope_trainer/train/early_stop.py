"""train.sh --early-stop W: a run ends at an evaluation once its held-out makespan has stopped improving.

The rule of issue 15: at an evaluation at iteration i >= 2W, the run stops when its best held-out makespan so far,
best(i), is above (1 - MIN_GAIN) * best(i - W), i.e. the last W iterations bettered it by less than 0.5 %
(W = 1000: "i >= 2000 and best(i) > 0.995 * best(i - 1000)"). best(j) is the lowest `eval_makespan_mean_s` of the
evaluations at iterations <= j.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["MIN_GAIN", "Plateau", "plateau"]

MIN_GAIN = 0.005
"""the relative improvement of the best held-out makespan over W iterations below which a run stops"""


@dataclass(frozen=True)
class Plateau:
    """Why a run stops at `iteration`: its best held-out makespan then and W iterations before."""

    iteration: int
    window: int
    best_s: float
    best_before_s: float

    def describe(self) -> str:
        gain = 1 - self.best_s / self.best_before_s
        return (f"early stop at iteration {self.iteration}: best held-out makespan {self.best_s:.1f} s, "
                f"{self.best_before_s:.1f} s by iteration {self.iteration - self.window} ({100 * gain:.2f} % better "
                f"in {self.window} iterations, under {100 * MIN_GAIN:g} %)")


def _best_until(evaluations: Mapping[int, float], iteration: int) -> float | None:
    values = [makespan for at, makespan in evaluations.items() if at <= iteration]
    return min(values) if values else None


def plateau(evaluations: Mapping[int, float], iteration: int, window: int) -> Plateau | None:
    """The plateau that stops the run at `iteration` ({iteration: held-out makespan} of every evaluation so far,
    this one included), or None: it goes on (also before 2W, or without an evaluation W iterations back)."""
    if iteration < 2 * window or iteration not in evaluations:
        return None
    best, before = _best_until(evaluations, iteration), _best_until(evaluations, iteration - window)
    if best is None or before is None or best <= (1 - MIN_GAIN) * before:
        return None
    return Plateau(iteration, window, best, before)

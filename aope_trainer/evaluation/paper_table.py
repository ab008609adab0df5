"""The paper's makespan table (AOPE_SPEC.md §19.1) beside ours, from the committed results files.

    python -m aope_trainer.evaluation.paper_table [--results aope_trainer/results] [--out table.md]

Each of our cells comes from one file of the results directory: random choice from `evaluate_random_<O>.json`,
the rule-based row from `rule_sweep_<O>.json` (its best combination), each framework from
`evaluate_<framework>_<O>.json` (evaluate.sh of its policy on 192 seeds). A cell without its file says "not yet".
The table's runs are training seed 1; a framework also evaluated from runs of other training seeds
(`evaluate_<framework>_<O>_seed<N>.json`, on the same episode seeds) gets a line below the table with each seed's
makespan and their mean ± std over the seeds. Prints the table as markdown (and writes it to --out).
"""

from __future__ import annotations

import json
import re
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aope_interfaces_py.provenance import COMMITTED_RESULTS
from aope_interfaces_py.cli import check_output_file, command_main, option

__all__ = ["ORDER_SETS", "PAPER", "Cell", "PaperTableConfig", "SeedSpread", "main", "results_markdown", "seed_spreads",
           "spread_markdown", "table_cells", "table_markdown"]

ORDER_SETS = ("LM", "HM")
PAPER: dict[str, tuple[str, tuple[float, float], tuple[float, float]]] = {
    # row key: (method as the paper names it, LM mean ± std, HM mean ± std), §19.1
    "random": ("Random choice", (5385.0, 188.9), (5227.8, 180.6)),
    "rule": ("Rule-based (best of 4096)", (3273.4, 110.6), (3599.5, 120.1)),
    "illr": ("MARL: ILLR", (3278.2, 120.2), (3334.2, 103.9)),
    "ilgr": ("MARL: ILGR", (2941.9, 62.9), (2975.9, 90.8)),
    "cdic": ("MARL: CDIC", (2914.9, 87.5), (2891.3, 102.8)),
    "cdsc-mc": ("MARL: CDSC (MC)", (2884.7, 94.9), (2793.1, 123.2)),
    "cdsc": ("MARL: CDSC (GAE)", (2834.3, 69.4), (2638.2, 101.3)),
}
"""the paper's Table "Comparison of Makespans among Different Control Methods" (192 rollouts each)"""


@dataclass(frozen=True)
class Cell:
    """One method on one order set: ours (None until its results file exists) and the paper's."""

    row: str
    orders: str
    paper_mean_s: float
    paper_std_s: float
    mean_s: float | None = None
    std_s: float | None = None
    source: str | None = None
    """the results file ours comes from"""
    detail: str = ""
    """e.g. the rule combination"""

    @property
    def change_pct(self) -> float | None:
        return None if self.mean_s is None else 100.0 * (self.mean_s / self.paper_mean_s - 1.0)


def _not_results(path: Path, row: str, error: Exception) -> ValueError:
    return ValueError(f"{path}: not a results file of {row} ({type(error).__name__}: {error})")


def _read(path: Path, row: str) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise _not_results(path, row, error) from None


def _ours(results: Path, row: str, orders: str) -> tuple[float, float, str, str] | None:
    """(mean, std, file name, detail) of a row's results file, or None."""
    name = f"rule_sweep_{orders}.json" if row == "rule" else f"evaluate_{row}_{orders}.json"
    path = results / name
    if not path.is_file():
        return None
    data = _read(path, row)
    try:
        if row == "rule":
            return float(data["best_mean_s"]), float(data["best_std_s"]), name, data["best"]["name"]
        return float(data["mean_s"]), float(data["std_s"]), name, ""
    except (KeyError, TypeError, ValueError) as error:
        raise _not_results(path, row, error) from None


def table_cells(results: Path) -> list[Cell]:
    """Every cell of the table, rows in the paper's order, LM before HM."""
    cells = []
    for row, (_, *paper) in PAPER.items():
        for orders, (paper_mean, paper_std) in zip(ORDER_SETS, paper, strict=True):
            ours = _ours(results, row, orders)
            cell = Cell(row, orders, paper_mean, paper_std)
            if ours is not None:
                mean, std, source, detail = ours
                cell = Cell(row, orders, paper_mean, paper_std, mean, std, source, detail)
            cells.append(cell)
    return cells


def table_markdown(cells: list[Cell]) -> str:
    def ours(cell: Cell) -> str:
        if cell.mean_s is None:
            return "not yet"
        detail = f" ({cell.detail})" if cell.detail else ""
        return f"{cell.mean_s:.1f} ± {cell.std_s:.1f} s{detail}, {cell.change_pct:+.1f} %"

    by_key = {(cell.row, cell.orders): cell for cell in cells}
    lines = ["| method | LM: ours (vs paper) | LM: paper | HM: ours (vs paper) | HM: paper |",
             "|---|---|---|---|---|"]
    for row, (method, *_) in PAPER.items():
        lm, hm = (by_key[row, orders] for orders in ORDER_SETS)
        lines.append(f"| {method} | {ours(lm)} | {lm.paper_mean_s:.1f} ± {lm.paper_std_s:.1f} s | {ours(hm)} |"
                     f" {hm.paper_mean_s:.1f} ± {hm.paper_std_s:.1f} s |")
    return "\n".join(lines)


@dataclass(frozen=True)
class SeedSpread:
    """One framework on one order set trained with several seeds: each training seed's mean makespan (on the same
    episode seeds) and the paper's."""

    row: str
    orders: str
    paper_mean_s: float
    makespans_s: tuple[tuple[int, float], ...]
    """(training seed, mean makespan), seed 1 (the table's run) first"""

    @property
    def mean_s(self) -> float:
        return statistics.fmean(mean for _, mean in self.makespans_s)

    @property
    def std_s(self) -> float:
        """the sample standard deviation over the training seeds"""
        return statistics.stdev(mean for _, mean in self.makespans_s)


def seed_spreads(results: Path, cells: list[Cell]) -> list[SeedSpread]:
    """The frameworks evaluated from runs of training seeds besides the table's seed 1, in the table's order."""
    spreads = []
    for cell in cells:
        if cell.mean_s is None or cell.row == "rule":
            continue
        base = _read(results / f"evaluate_{cell.row}_{cell.orders}.json", cell.row)
        makespans = [(1, cell.mean_s)]
        for path in sorted(results.glob(f"evaluate_{cell.row}_{cell.orders}_seed*.json")):
            seed = re.fullmatch(rf"evaluate_{re.escape(cell.row)}_{cell.orders}_seed(\d+)\.json", path.name)
            if seed is None or int(seed[1]) < 2:
                raise ValueError(f"{path}: not evaluate_{cell.row}_{cell.orders}_seed<N>.json with a training seed "
                                 "N ≥ 2 (seed 1 is the table's)")
            data = _read(path, cell.row)
            if data.get("seeds") != base.get("seeds"):
                raise ValueError(f"{path}: episode seeds {data.get('seeds')}, but the table's "
                                 f"{cell.source} has {base.get('seeds')}")
            try:
                makespans.append((int(seed[1]), float(data["mean_s"])))
            except (KeyError, TypeError, ValueError) as error:
                raise _not_results(path, cell.row, error) from None
        if len(makespans) > 1:
            spreads.append(SeedSpread(cell.row, cell.orders, cell.paper_mean_s,
                                      tuple(sorted(makespans))))
    return spreads


def spread_markdown(spreads: list[SeedSpread]) -> str:
    """A line per spread: each training seed's makespan, their mean ± std over the seeds, against the paper."""
    lines = []
    for spread in spreads:
        seeds = ", ".join(str(seed) for seed, _ in spread.makespans_s)
        means = ", ".join(f"{mean:.1f}" for _, mean in spread.makespans_s)
        change = 100.0 * (spread.mean_s / spread.paper_mean_s - 1.0)
        lines.append(f"- {PAPER[spread.row][0]} on {spread.orders}, training seeds {seeds}: {means} s; over the seeds "
                     f"{spread.mean_s:.1f} ± {spread.std_s:.1f} s, {change:+.1f} % on the paper's "
                     f"{spread.paper_mean_s:.1f} s")
    return "\n".join(lines)


def results_markdown(results: Path) -> str:
    """The table, and below it the spread over training seeds where there is one."""
    cells = table_cells(results)
    spreads = spread_markdown(seed_spreads(results, cells))
    return table_markdown(cells) + (f"\n\n{spreads}" if spreads else "")


@dataclass(frozen=True, kw_only=True)
class PaperTableConfig:
    results: str = option(str(COMMITTED_RESULTS), help="the results directory to read")
    out: str | None = option(None, help="also write the markdown table to this file")

    def __post_init__(self) -> None:
        if not Path(self.results).is_dir():
            raise ValueError(f"--results {self.results}: not a directory")
        check_output_file("--out", self.out)


def _run(config: PaperTableConfig, argv: list[str]) -> int:
    text = results_markdown(Path(config.results))
    print(text)
    if config.out:
        Path(config.out).write_text(text + "\n", encoding="utf-8")
    return 0


main = command_main(PaperTableConfig, "paper_table", __doc__, _run, errors=(ValueError,))


if __name__ == "__main__":
    raise SystemExit(main())

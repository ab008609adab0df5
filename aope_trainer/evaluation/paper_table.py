"""The paper's makespan table (AOPE_SPEC.md §19.1) beside ours, from the committed results files.

    python -m aope_trainer.evaluation.paper_table [--results aope_trainer/results] [--out table.md]

Each of our cells comes from one file of the results directory: random choice from `evaluate_random_<O>.json`,
the rule-based row from `rule_sweep_<O>.json` (its best combination), each framework from
`evaluate_<framework>_<O>.json` (evaluate.sh of its policy on 192 seeds). A cell without its file says "not yet".
Prints the table as markdown (and writes it to --out).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aope_interfaces_py.provenance import COMMITTED_RESULTS
from aope_interfaces_py.cli import check_output_file, command_main, option

__all__ = ["ORDER_SETS", "PAPER", "Cell", "PaperTableConfig", "main", "table_cells", "table_markdown"]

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


def _ours(results: Path, row: str, orders: str) -> tuple[float, float, str, str] | None:
    """(mean, std, file name, detail) of a row's results file, or None."""
    name = f"rule_sweep_{orders}.json" if row == "rule" else f"evaluate_{row}_{orders}.json"
    path = results / name
    if not path.is_file():
        return None
    try:
        data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        if row == "rule":
            return float(data["best_mean_s"]), float(data["best_std_s"]), name, data["best"]["name"]
        return float(data["mean_s"]), float(data["std_s"]), name, ""
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: not a results file of {row} ({type(error).__name__}: {error})") from None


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


@dataclass(frozen=True, kw_only=True)
class PaperTableConfig:
    results: str = option(str(COMMITTED_RESULTS), help="the results directory to read")
    out: str | None = option(None, help="also write the markdown table to this file")

    def __post_init__(self) -> None:
        if not Path(self.results).is_dir():
            raise ValueError(f"--results {self.results}: not a directory")
        check_output_file("--out", self.out)


def _run(config: PaperTableConfig, argv: list[str]) -> int:
    text = table_markdown(table_cells(Path(config.results)))
    print(text)
    if config.out:
        Path(config.out).write_text(text + "\n", encoding="utf-8")
    return 0


main = command_main(PaperTableConfig, "paper_table", __doc__, _run, errors=(ValueError,))


if __name__ == "__main__":
    raise SystemExit(main())

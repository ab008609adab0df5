"""A run's log: `RUN/log.csv`, one row per iteration, and the same numbers as TensorBoard scalars in `RUN/tb/`.

The columns are fixed by the first row (TIMING_COLUMNS tell which ones a resumed or repeated run may differ in).
A resumed run keeps the rows up to its checkpoint's iteration and drops any written after it, so the log of an
interrupted and resumed run equals that of an uninterrupted one, timing columns aside. Numbers are written as
`%.7g` (float32 precision and a little more: the learner computes in float32), wall seconds to the millisecond;
a log written before that rule is rewritten in it by

    python -m aope_trainer.train.log --reformat RUN/log.csv
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys
from pathlib import Path
from typing import Any

from aope_interfaces_py.files import write_text_atomic

__all__ = ["BASE_COLUMNS", "LOG_CSV", "TIMING_COLUMNS", "RunLog", "read_log", "reformat_log"]

LOG_CSV = "log.csv"
"""the log's file name in the run directory"""

BASE_COLUMNS = ("iteration", "episodes", "transitions", "makespan_mean_s", "makespan_std_s", "return_mean",
                "eval_makespan_mean_s", "lr_actor", "lr_critic")
TIMING_COLUMNS = ("iter_s", "collect_s", "write_s", "read_s", "update_s", "eval_s")
"""wall-clock seconds: the only columns that depend on the machine"""


def read_log(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as file:
        return list(csv.DictReader(file))


def _text(column: str, value: Any) -> str:
    """A cell as log.csv holds it: empty for none, wall seconds to 3 decimals, other floats as %.7g."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return f"{value:.3f}" if column in TIMING_COLUMNS else f"{value:.7g}"
    return str(value)


def _write_rows(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    """The whole log at once, atomically (a stop half-way leaves the previous file)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([_text(column, row.get(column)) for column in columns] for row in rows)
    write_text_atomic(path, buffer.getvalue())


def _number(cell: str) -> int | float | None:
    """A cell read back: integers stay exact, anything else is a float."""
    if cell == "":
        return None
    try:
        return int(cell)
    except ValueError:
        return float(cell)


def reformat_log(path: str | Path) -> None:
    """Rewrite a log.csv written before the %.7g / 3-decimal rule in it (the same rows and columns)."""
    path = Path(path)
    rows = read_log(path)
    with open(path, newline="", encoding="utf-8") as file:
        columns = next(csv.reader(file))
    _write_rows(path, columns, [{column: _number(row[column]) for column in columns} for row in rows])


class RunLog:
    """Appends iteration rows to RUN/log.csv and TensorBoard; `keep_until(i)` first when resuming."""

    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.path = run_dir / LOG_CSV
        self._columns: list[str] | None = None
        self._tensorboard_dir = run_dir / "tb" if tensorboard else None
        self._tensorboard: Any = None
        if tensorboard:
            # imported here (seconds on a loaded machine), not in the first iteration's time; the writer, and its
            # directory, only with the first row
            from torch.utils.tensorboard import SummaryWriter

            self._summary_writer = SummaryWriter
        if self.path.exists():
            with open(self.path, newline="", encoding="utf-8") as file:
                header = next(csv.reader(file), None)
            self._columns = header or None

    def keep_until(self, iteration: int) -> None:
        """Drop the rows after `iteration` (written by a run that was interrupted before its next checkpoint)."""
        if not self.path.exists() or self._columns is None:
            return
        rows = [row for row in read_log(self.path) if int(row["iteration"]) <= iteration]
        _write_rows(self.path, self._columns, rows)

    def write(self, row: dict[str, Any]) -> None:
        if self._columns is None:
            extra = sorted(key for key in row if key not in BASE_COLUMNS and key not in TIMING_COLUMNS)
            self._columns = [*BASE_COLUMNS, *extra, *TIMING_COLUMNS]
            with open(self.path, "w", newline="", encoding="utf-8") as file:
                csv.writer(file, lineterminator="\n").writerow(self._columns)
        unknown = sorted(set(row) - set(self._columns))
        if unknown:
            raise ValueError(f"{self.path}: row has columns the log does not: {', '.join(unknown)}")
        with open(self.path, "a", newline="", encoding="utf-8") as file:  # closed: the row survives a kill
            cells = [_text(column, row.get(column)) for column in self._columns]
            csv.writer(file, lineterminator="\n").writerow(cells)
        self._scalars(row)

    def sync(self) -> None:
        """The rows written so far onto the disk and TensorBoard's scalars into their file (the trainer calls it
        before each checkpoints/latest: a machine that goes away keeps the rows its resume needs)."""
        if self.path.exists():
            with open(self.path, "rb") as file:
                os.fsync(file.fileno())
        if self._tensorboard is not None:
            self._tensorboard.flush()

    def _scalars(self, row: dict[str, Any]) -> None:
        if self._tensorboard_dir is None:
            return
        if self._tensorboard is None:
            self._tensorboard = self._summary_writer(str(self._tensorboard_dir))
        step = int(row["iteration"])
        for key, value in row.items():
            if key != "iteration" and isinstance(value, (int, float)) and not math.isnan(float(value)):
                self._tensorboard.add_scalar(key, value, step)

    def close(self) -> None:
        if self._tensorboard is not None:
            self._tensorboard.close()
            self._tensorboard = None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m aope_trainer.train.log", description=reformat_log.__doc__)
    parser.add_argument("--reformat", metavar="LOG_CSV", nargs="+", required=True)
    for path in parser.parse_args(argv).reformat:
        reformat_log(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Provenance: what every results file carries — the command that made it and the code revision it ran — and the
rule that a figure committed with the repository comes from committed code."""

from __future__ import annotations

import shlex
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from aope_interfaces_py.cli import check_output_file
from aope_interfaces_py.files import write_json_atomic

__all__ = ["COMMITTED_RESULTS", "REPO_ROOT", "check_results_file", "code_revision", "command_line", "provenance",
           "write_rows"]

REPO_ROOT = Path(__file__).resolve().parents[1]
COMMITTED_RESULTS = REPO_ROOT / "aope_trainer" / "results"
"""Where the measured results that the README quotes are committed."""
_DIRTY = "+dirty"


def code_revision() -> str:
    """`git rev-parse HEAD` of the repository, with '+dirty' when tracked files differ from it — the committed
    results (aope_trainer/results/) aside: they are what the code makes (a training run beside keeps changing its
    state there), not code."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        changes = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                  f":(exclude){COMMITTED_RESULTS.relative_to(REPO_ROOT)}"], cwd=REPO_ROOT,
                                 capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (_DIRTY if changes else "")


def command_line(module: str, argv: Sequence[str]) -> str:
    return shlex.join(["python", "-m", module, *argv])


def provenance(module: str, argv: Sequence[str]) -> dict[str, str]:
    """What every results file carries: the command that made it and the code revision it ran."""
    return {"command": command_line(module, argv), "code_revision": code_revision()}


def write_rows(path: str, rows: Sequence[Mapping[str, Any]], module: str, argv: Sequence[str], **common: Any) -> None:
    """A benchmark's rows as one JSON list, each row with the `common` fields and the provenance of its command."""
    made_by = provenance(module, argv)
    write_json_atomic(path, [{**row, **common, **made_by} for row in rows])


def check_results_file(flag: str, path: str | None) -> None:
    """A results file to write (cli.check_output_file), and one in COMMITTED_RESULTS only from committed code:
    a figure must name the revision that made it, so a tree with uncommitted changes is refused before any
    work starts (ValueError naming the flag and the value)."""
    check_output_file(flag, path)
    if path is not None and Path(path).resolve().is_relative_to(COMMITTED_RESULTS.resolve()):
        revision = code_revision()
        if revision.endswith(_DIRTY) or revision == "unknown":
            raise ValueError(f"{flag} {path}: results committed in {COMMITTED_RESULTS.relative_to(REPO_ROOT)}/ must "
                             f"come from committed code, but the revision is {revision} (commit first)")

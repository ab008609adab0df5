"""Files written whole: through a side file and a rename, so that a reader (launch.sh following a node, a resumed
run) never sees half a file."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["write_json_atomic", "write_text_atomic"]


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write `text` to `path` through `<path>.partial` and a rename."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text, encoding="utf-8")
    os.replace(partial, path)


def write_json_atomic(path: str | Path, data: Any) -> None:
    """`data` as indented JSON (one space), a newline at the end, written whole."""
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")

"""README.md's "Where a change goes" is true: it has a row for each kind of change it must cover, and every place a
row names as `file::name` is a file of the repository that defines that name (a Python module: a top-level def,
class or assignment, `Class.member` for a member; C++: a class, struct, enum or function definition). Moving a
definition means changing its row of the README, nothing here."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEADING = "### Where a change goes"
REQUIRED_ROWS = ("a policy kind (Python)", "a policy kind (compiled", "a message field", "a topic",
                 "a training framework", "a bag's chunking")
"""The kinds of change the table must cover (each the start of a row's first cell)."""
_PLACE = re.compile(r"`([\w./-]+\.(?:py|pyi|cpp|hpp|txt))::([\w.]+)`")


def change_rows(readme: str) -> dict[str, list[tuple[str, str]]]:
    """The table under HEADING: kind of change → the (file, name) places its row names, in order."""
    if HEADING not in readme:
        return {}
    section = readme[readme.index(HEADING) + len(HEADING):]
    section = section[: min((i for i in (section.find("\n## "), section.find("\n### ")) if i >= 0), default=None)]
    rows = {}
    for line in section.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if line.startswith("|") and len(cells) == 2 and not set(cells[0]) <= set("-") and cells[0] != "change":
            rows[cells[0]] = _PLACE.findall(cells[1])
    return rows


def _python_defines(path: Path, name: str) -> bool:
    scope: list[ast.stmt] = ast.parse(path.read_text(encoding="utf-8"), filename=str(path)).body
    *outer, last = name.split(".")
    for part in outer:
        classes = [node for node in scope if isinstance(node, ast.ClassDef) and node.name == part]
        if not classes:
            return False
        scope = classes[0].body
    for node in scope:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == last:
            return True
        targets = (node.targets if isinstance(node, ast.Assign) else [node.target]
                   if isinstance(node, ast.AnnAssign) else [])
        if any(isinstance(target, ast.Name) and target.id == last for target in targets):
            return True
    return False


def _cpp_defines(path: Path, name: str) -> bool:
    text = path.read_text(encoding="utf-8")
    word = re.escape(name)
    return bool(re.search(rf"\b(?:class|struct|enum(?:\s+class)?)\s+{word}\b", text)
                or re.search(rf"\b{word}\s*\([^;{{}}]*\)\s*(?:const\s*)?\{{", text))


def place_problem(root: Path, file: str, name: str) -> str | None:
    """Why `file::name` is not a place of the repository at root (None: it is)."""
    path = root / file
    if not path.is_file():
        return f"{file} does not exist"
    defines = _python_defines if path.suffix in (".py", ".pyi") else _cpp_defines
    return None if defines(path, name) else f"{file} defines no {name}"


def map_problems(root: Path) -> list[str]:
    rows = change_rows((root / "README.md").read_text(encoding="utf-8"))
    problems = [f"README.md: no row for {kind!r} under {HEADING!r}" for kind in REQUIRED_ROWS
                if not any(row.startswith(kind) for row in rows)]
    problems += [f"README.md row {kind!r} names no file::name place" for kind, places in rows.items() if not places]
    problems += [f"README.md row {kind!r}: {problem}" for kind, places in rows.items() for file, name in places
                 if (problem := place_problem(root, file, name))]
    return problems


def test_every_place_the_readme_names_for_a_change_exists():
    problems = map_problems(ROOT)
    assert not problems, "\n".join(problems)


def _tree(root: Path, rows: list[str], files: dict[str, str]) -> Path:
    table = "\n".join(["| change | where it goes |", "|---|---|", *rows])
    (root / "README.md").write_text(f"# x\n\n## Map\n\n{HEADING}\n\n{table}\n\n## Next\n", encoding="utf-8")
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text, encoding="utf-8")
    return root


_ALL_ROWS = [f"| {kind}{')' if kind.endswith('(compiled') else ''} | `pkg/m.py::f` |" for kind in REQUIRED_ROWS]


def test_the_check_finds_each_name_where_the_row_says(tmp_path):
    root = _tree(tmp_path, [
        *_ALL_ROWS,
        "| extra | `pkg/m.py::TABLE`, `pkg/m.py::Holder.member`, `pkg/m.py::annotated`, `src/a.cpp::play`, "
        "`src/a.hpp::Kind` |",
    ], {"pkg/m.py": "TABLE = {}\nannotated: int = 1\ndef f():\n    pass\nclass Holder:\n    def member(self): ...\n",
        "src/a.cpp": "int play(const Kind& kind,\n         int n) {\n    return n;\n}\n",
        "src/a.hpp": "struct Kind {\n    int n;\n};\n"})
    assert map_problems(root) == []


@pytest.mark.parametrize("place, problem", [
    ("`pkg/gone.py::f`", "pkg/gone.py does not exist"),
    ("`pkg/m.py::g`", "pkg/m.py defines no g"),
    ("`pkg/m.py::Holder.other`", "pkg/m.py defines no Holder.other"),
    ("`pkg/m.py::used`", "pkg/m.py defines no used"),  # named in a call only, not defined
    ("`src/a.cpp::decl`", "src/a.cpp defines no decl"),  # declared, not defined
])
def test_the_check_names_the_row_and_the_missing_place(tmp_path, place, problem):
    root = _tree(tmp_path, [*_ALL_ROWS, f"| a topic again | {place} |"], {
        "pkg/m.py": "def f():\n    return used(1)\nclass Holder:\n    member = 1\n",
        "src/a.cpp": "int decl(int n);\n"})
    assert map_problems(root) == [f"README.md row 'a topic again': {problem}"]


def test_the_check_names_a_kind_of_change_without_a_row(tmp_path):
    root = _tree(tmp_path, [row for row in _ALL_ROWS if "chunking" not in row], {"pkg/m.py": "def f(): ...\n"})
    assert map_problems(root) == [f"README.md: no row for \"a bag's chunking\" under {HEADING!r}"]

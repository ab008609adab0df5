"""The packages are layers and every import points down: aope_interfaces_py ← aope_sim_node ← aope_agents ←
aope_trainer. Parsed from the source (no import is executed), so an upward or circular import anywhere, even
inside a function, fails here with its file and line."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("aope_interfaces_py", "aope_sim_node", "aope_agents", "aope_trainer")
"""lowest first: a module may import its own package and the packages before it"""


def _modules(root: Path) -> dict[str, Path]:
    found = {}
    for package in LAYERS:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imports(root: Path, modules: dict[str, Path], path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every project import in the file, at any depth."""
    tree = ast.parse(path.read_text(), filename=str(path))
    module = ".".join(path.relative_to(root).with_suffix("").parts)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing module's package
                base = module.split(".")[: -node.level]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            # `from pkg import mod` imports a module when pkg.mod is one
            found += [(node.lineno, f"{name}.{a.name}" if f"{name}.{a.name}" in modules else name) for a in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in LAYERS]


def _layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def upward_imports(root: Path) -> list[str]:
    modules = _modules(root)
    return [f"{path.relative_to(root)}:{line}: {module} imports {target} (a higher layer)"
            for module, path in modules.items() for line, target in _imports(root, modules, path)
            if _layer(target) > _layer(module)]


def import_cycles(root: Path) -> list[str]:
    modules = _modules(root)
    edges = {module: _imports(root, modules, path) for module, path in modules.items()}
    graph = {module: {_owner(modules, target) for _, target in found} - {module, None} for module, found in edges.items()}
    lines = {(module, _owner(modules, target)): line for module, found in edges.items() for line, target in found}
    cycles = []
    for start in graph:
        stack, seen = [(start, [start])], set()
        while stack:
            node, trail = stack.pop()
            for nxt in graph.get(node, ()):
                if nxt == start:
                    hops = zip(trail, trail[1:] + [start])
                    cycles.append(" -> ".join(f"{modules[a].relative_to(root)}:{lines[(a, b)]}" for a, b in hops))
                elif nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, trail + [nxt]))
    return sorted(set(cycles))


def _owner(modules: dict[str, Path], target: str) -> str | None:
    """The project module an import name refers to (a name imported from a module belongs to that module)."""
    while target and target not in modules:
        target = target.rpartition(".")[0]
    return target or None


def test_every_import_points_down_the_layers():
    assert not upward_imports(ROOT), "\n".join(upward_imports(ROOT))


def test_no_module_imports_itself_through_a_cycle():
    cycles = import_cycles(ROOT)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, source in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(source)
    return root


@pytest.mark.parametrize("source, message", [
    ("from aope_trainer.data import dataset\n", "imports aope_trainer.data.dataset"),
    ("def f():\n    import aope_agents.ros.node\n", "imports aope_agents.ros.node"),
])
def test_the_check_names_the_file_and_line_of_an_upward_import(tmp_path, source, message):
    root = _tree(tmp_path, {"aope_sim_node/probe.py": "import numpy\n" + source,
                            "aope_agents/ros/node.py": "", "aope_trainer/data/dataset.py": ""})
    (found,) = upward_imports(root)
    assert found.startswith("aope_sim_node/probe.py:")
    assert f"aope_sim_node.probe {message}" in found


def test_the_check_names_a_cycle_hop_by_hop(tmp_path):
    root = _tree(tmp_path, {"aope_agents/a.py": "\n\nfrom aope_agents import b\n",
                            "aope_agents/b.py": "from aope_agents.a import x\n",
                            "aope_agents/c.py": "from aope_agents import a\n"})
    assert import_cycles(root) == ["aope_agents/a.py:3 -> aope_agents/b.py:1", "aope_agents/b.py:1 -> aope_agents/a.py:3"]


def test_the_readme_map_matches_the_tree():
    """Every package directory with modules of its own is in README.md's map, and every directory the map names exists."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("## Map of the code"):]
    section = section[: section.find("\n## ", 1)]
    packages = {path.parent.relative_to(ROOT).as_posix() for path in _modules(ROOT).values() if path.name != "__init__.py"}
    missing = sorted(package for package in packages if f"`{package}/`" not in section)
    assert not missing, f"README.md's map of the code does not name: {', '.join(missing)}"
    named = set(re.findall(r"`((?:aope_\w+)(?:/\w+)*)/`", section))
    gone = sorted(name for name in named if not (ROOT / name).is_dir())
    assert not gone, f"README.md's map of the code names directories that do not exist: {', '.join(gone)}"


CORE_WRAPPER = "aope_sim_node/sim/compiled.py"
"""The compiled core's one public wrapper: no other module of any layer imports the private extension."""


def core_imports(root: Path) -> list[str]:
    """file:line of every import of the private `aope_sim_node.sim._core` outside CORE_WRAPPER, at any depth."""
    found = []
    for path in _modules(root).values():
        relative = path.relative_to(root).as_posix()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [f"{node.module}.{alias.name}" for alias in node.names] + [node.module or ""]
            else:
                continue
            if relative != CORE_WRAPPER and any(name == "_core" or name.endswith("._core") or "._core." in name
                                                for name in names):
                found.append(f"{relative}:{node.lineno}")
    return found


def test_only_the_wrapper_imports_the_compiled_core():
    found = core_imports(ROOT)
    assert not found, f"import the compiled core through {CORE_WRAPPER}, not directly: {', '.join(found)}"


def test_the_core_check_names_the_file_and_line(tmp_path):
    root = _tree(tmp_path, {CORE_WRAPPER: "from aope_sim_node.sim import _core\n",
                            "aope_agents/m.py": "import os\n\ndef f():\n    from aope_sim_node.sim import _core\n",
                            "aope_sim_node/n.py": "from aope_sim_node.sim._core import Sim\n",
                            "aope_trainer/ok.py": "from aope_sim_node.sim.compiled import Sim\n"})
    assert sorted(core_imports(root)) == ["aope_agents/m.py:4", "aope_sim_node/n.py:1"]

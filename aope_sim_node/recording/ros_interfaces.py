"""The message definitions and type hashes of ROS interfaces, read from the installed interface packages (no ROS
import): what rosbag2 stores of each recorded type, the .msg text with its dependencies (a `ros2msg` schema) and the
RIHS01 hash (the channel's `topic_type_hash` and metadata.yaml's `type_description_hash`).
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from pathlib import Path

from aope_sim_node.recording.errors import BagError

__all__ = ["message_definition", "type_hash"]

_DEFINITION_SEPARATOR = "=" * 80
_PRIMITIVES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string wstring".split()
)


def _share_dirs() -> list[Path]:
    prefixes = [Path(sys.prefix)] + [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [prefix / "share" for prefix in prefixes]


def _interface_file(type_name: str, suffix: str) -> Path:
    package, kind, name = _split_type(type_name)
    for share in _share_dirs():
        candidate = share / package / kind / f"{name}{suffix}"
        if candidate.is_file():
            return candidate
    searched = ", ".join(str(s) for s in _share_dirs())
    raise BagError(f"interface {type_name}: no {package}/{kind}/{name}{suffix} under {searched}")


def _split_type(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise BagError(f"interface type {type_name!r}: expected 'pkg/msg/Type' or 'pkg/Type'")


def _field_dependencies(text: str, package: str) -> set[str]:
    """The non-primitive field types of a .msg text, as 'pkg/Type' (rosbag2's dependency naming)."""
    dependencies = set()
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split()
        if not tokens:
            continue
        base = re.sub(r"\[.*\]$", "", tokens[0]).split("<=")[0]
        if base in _PRIMITIVES:
            continue
        dependencies.add(base if "/" in base else f"{package}/{base}")
    return dependencies


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The ros2msg schema text rosbag2 stores: the type's .msg text, then each dependency (depth first, sorted,
    once) after a line of 80 '=' and 'MSG: pkg/Type'."""
    seen: set[str] = set()

    def full_text(name: str) -> str:
        text = _interface_file(name, ".msg").read_text()
        result = text
        for dependency in sorted(_field_dependencies(text, _split_type(name)[0])):
            if dependency not in seen:
                seen.add(dependency)
                result += f"\n{_DEFINITION_SEPARATOR}\nMSG: {dependency}\n" + full_text(dependency)
        return result

    return full_text(type_name)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The type's RIHS01 hash: the first entry of type_hashes in <pkg>/msg/<Type>.json."""
    path = _interface_file(type_name, ".json")
    try:
        return str(json.loads(path.read_text())["type_hashes"][0]["hash_string"])
    except (ValueError, KeyError, IndexError) as error:
        raise BagError(f"{path}: no type_hashes[0].hash_string ({error})") from None

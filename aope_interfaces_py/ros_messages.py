"""ROS message classes with their C type support loaded, the one way this project loads them.

ROS messages load their type support through rosidl_generator_py, whose package also imports its code generator
(lark, rosidl_parser, ...: ~0.1 s of CPU in every node's start-up, measured, and lark warns that sre_parse is
deprecated) unless that import fails, which the package tolerates; nothing here generates code.
"""

from __future__ import annotations

import sys
from typing import TypeVar

__all__ = ["with_type_support"]

sys.modules.setdefault("rosidl_generator_py.generate_py_impl", None)  # type: ignore[arg-type]

_Message = TypeVar("_Message", bound=type)


def with_type_support(message_class: _Message) -> _Message:
    """`message_class` once its type support is loaded (serialising it then needs no further import)."""
    message_class.__class__.__import_type_support__()  # type: ignore[attr-defined]
    return message_class

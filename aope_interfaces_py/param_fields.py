"""A node's config dataclass fields, each one declared ROS parameter (aope_interfaces_py.params declares them).

Its default gives the type, the metadata the description ("help"), an optional integer/float range ("min"/"max")
and whether it may change at run time ("dynamic", read-only otherwise). The node reads all of them once into the
dataclass, whose __post_init__ validates them (ConfigError names the parameter and the bad value). No ROS import:
a launcher declares its options from these fields without loading rclpy.
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["EXIT_CONFIG", "ConfigError", "config_field"]

EXIT_CONFIG = 2
"""Every node's exit code for a bad parameter, order set or command line."""


class ConfigError(ValueError):
    """A configuration value that is out of range or malformed; the message names the parameter."""


def config_field(default: Any, help: str, minimum: float | None = None, maximum: float | None = None,
                 dynamic: bool = False) -> Any:
    """A dataclass field that is also a ROS parameter (see the module docstring)."""
    return dataclasses.field(default=default, metadata={"help": help, "min": minimum, "max": maximum,
                                                        "dynamic": dynamic})

"""The base of every bag writing and reading error (no ROS import)."""

from __future__ import annotations

__all__ = ["BagError"]


class BagError(Exception):
    """Base of every bag writing or reading error; the message names the file."""

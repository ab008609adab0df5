"""The exceptions of aope_agents: every one derives from PolicyError and names the bad value."""

from __future__ import annotations

__all__ = ["NoValidActionError", "PolicyError", "PolicySpecError", "ReplayMismatchError", "TraceFormatError"]


class PolicyError(Exception):
    """Base of every policy error."""


class PolicySpecError(PolicyError, ValueError):
    """A policy spec string that does not parse (the message names the bad part)."""


class NoValidActionError(PolicyError, ValueError):
    """A request whose mask has no legal action."""


class TraceFormatError(PolicyError, ValueError):
    """A trace file that is not in the format of ../shared/vectors/README.md (names file and line)."""


class ReplayMismatchError(PolicyError, RuntimeError):
    """The simulator asks for a decision that differs from the replayed trace (names the decision k)."""

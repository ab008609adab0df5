"""The exceptions of aope_agents: every one derives from PolicyError and names the bad value."""

from __future__ import annotations

from aope_sim_node.sim.traces import TraceFormatError

__all__ = ["NoValidActionError", "PolicyError", "PolicySpecError", "ReplayMismatchError", "ReplayTraceError"]


class PolicyError(Exception):
    """Base of every policy error."""


class PolicySpecError(PolicyError, ValueError):
    """A policy spec string that does not parse (the message names the bad part)."""


class NoValidActionError(PolicyError, ValueError):
    """A request whose mask has no legal action."""


class ReplayTraceError(PolicyError, TraceFormatError):
    """A `replay:` trace that cannot be read: the trace reader's error, as a policy error."""


class ReplayMismatchError(PolicyError, RuntimeError):
    """The simulator asks for a decision that differs from the replayed trace (names the decision k)."""

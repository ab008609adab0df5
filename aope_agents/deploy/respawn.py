"""launch.sh --respawn N: which ended nodes the supervisor restarts, when, and what it tells (no ROS import).

An agent node or the standalone recorder that ends before the deployment's end, whatever its exit code but a bad
configuration's (the same start would fail again) or the fork server's loss (nothing left to start it), is restarted
up to N times per node, after a backoff of RESPAWN_BACKOFF_S doubling with each restart of that node up to
RESPAWN_BACKOFF_MAX_S, back to RESPAWN_BACKOFF_S once the node ran RESPAWN_STABLE_S since its last restart (a node
that fails now and then is not made to wait like one that fails again at once); each restart is one line on stderr
and an entry of the summary's `restarts`. The restarted node gets `restarts:=<its count>` (its health reports it; a
recorder with restarts > 0 continues the bag, recording.recovery) and, for an agent, the policy it had when it
ended: the spec it keeps in its policy file (parameter policy_path, rewritten at every change), so that a live swap
survives. The simulator is never restarted: its end ends the launch.

With --fallback an agent node that ended and is not restarted (no restart left, or none asked for) leaves the
launch running: the simulator's fallback answers its decisions from then on, at once, as a lost agent's (launch
lists it in the run directory's ended_agents.json, aope_sim_node.episode.side_channel); one line says so, and the
summary's `left_to_fallback` lists it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from aope_interfaces_py.param_fields import EXIT_CONFIG

__all__ = ["RESPAWN_BACKOFF_MAX_S", "RESPAWN_BACKOFF_S", "RESPAWN_STABLE_S", "Respawns", "policy_file"]

RESPAWN_BACKOFF_S = 0.5
RESPAWN_BACKOFF_MAX_S = 4.0
RESPAWN_STABLE_S = 30.0


def policy_file(run_dir: Path, name: str) -> Path:
    """Where agent node `name` keeps the spec of its current policy (its parameter policy_path)."""
    return run_dir / f"{name}.policy"


@dataclass
class _Restart:
    node: str
    restart: int
    reason: str
    at_s: float
    """wall seconds after the launch"""


class Respawns:
    """The restarts of one launch: those due, and those done (for the summary)."""

    def __init__(self, limit: int, launched_s: float) -> None:
        self.limit = limit
        self.launched_s = launched_s
        self.counts: dict[str, int] = {}
        self._backoffs: dict[str, int] = {}
        """the doublings of each node's next backoff: its restarts since it last ran RESPAWN_STABLE_S"""
        self._restarted_s: dict[str, float] = {}
        """when each node's last restart was due"""
        self._due: dict[str, float] = {}
        self._done: list[_Restart] = []
        self._left: dict[str, _Restart] = {}
        """the agents left to the fallback, by node name (restart: the restarts they had)"""

    @property
    def left(self) -> list[str]:
        """The agent nodes left to the fallback."""
        return list(self._left)

    def waiting(self, name: str) -> bool:
        """Whether node `name` ended and waits for its restart, or is left to the fallback (not a failure now)."""
        return name in self._due or name in self._left

    def leave_to_fallback(self, name: str, reason: str, now_s: float) -> str:
        """Agent node `name` ended for good (no restart): the fallback answers for it; the line that says so."""
        self._left[name] = _Restart(name, self.counts.get(name, 0), reason, now_s - self.launched_s)
        return f"{reason}: the simulator's fallback answers its decisions from now on"

    def schedule(self, name: str, code: int, lost: bool, reason: str, now_s: float) -> str | None:
        """Node `name` ended with `code` (`lost`: its end was not seen, the fork server ended): the line that says
        when it restarts, or None when it does not (no restart left, or one would fail again)."""
        count = self.counts.get(name, 0)
        if count >= self.limit or lost or code == EXIT_CONFIG:
            return None
        if now_s - self._restarted_s.get(name, -float("inf")) >= RESPAWN_STABLE_S:
            self._backoffs[name] = 0
        delay_s = min(RESPAWN_BACKOFF_S * 2 ** self._backoffs[name], RESPAWN_BACKOFF_MAX_S)
        self._backoffs[name] += 1
        self.counts[name] = count + 1
        self._due[name] = self._restarted_s[name] = now_s + delay_s
        self._done.append(_Restart(name, count + 1, reason, now_s - self.launched_s))
        return f"{reason}: restarting it in {delay_s:g} s (restart {count + 1} of {self.limit})"

    def due(self, now_s: float) -> list[str]:
        """The nodes whose restart is due now (taken off the list)."""
        names = [name for name, due_s in self._due.items() if due_s <= now_s]
        for name in names:
            del self._due[name]
        return names

    def left_summary(self) -> list[dict[str, object]]:
        """The summary's `left_to_fallback`: node, restarts (it had), reason, at_s (after the launch)."""
        return [{"node": r.node, "restarts": r.restart, "reason": r.reason, "at_s": round(r.at_s, 3)}
                for r in self._left.values()]

    def summary(self) -> list[dict[str, object]]:
        """The summary's `restarts`: node, restart (its number for the node), reason, at_s (after the launch)."""
        return [{"node": r.node, "restart": r.restart, "reason": r.reason, "at_s": round(r.at_s, 3)}
                for r in self._done]

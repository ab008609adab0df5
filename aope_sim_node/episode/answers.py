"""The simulator's checks of an agent's answer, without ROS: which answers it applies and why it refuses the others.

An answer is applied only when it is for the pending decision of the running episode, from the agent asked, with a
legal action. Every other one is refused with a reason: the codec's (`malformed`, `nan`), `unknown`, `stale`,
`out_of_range`, `masked` (codec.REJECT_REASONS, the keys of episode_end.rejected) or `duplicate` (a decision
applied already, e.g. the answer to a re-sent request: counted in episode_end.duplicates, not refused as an error).
An answer to a decision that the simulator's fallback policy answered (aope_sim_node.episode.fallback) came too late:
it is `stale`, refused and counted.
"""

from __future__ import annotations

from collections.abc import Container

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.codec import ActionMsg, CodecError, NonFiniteError
from aope_sim_node.sim.contract import DecisionRequest

__all__ = ["DUPLICATE", "Refusal", "answer_refusal", "undecodable"]

DUPLICATE = "duplicate"

Refusal = tuple[str, str]
"""(reason, explanation)"""


def undecodable(error: CodecError) -> Refusal:
    """The refusal of an answer the codec could not decode."""
    return "nan" if isinstance(error, NonFiniteError) else "malformed", str(error)


def answer_refusal(agent: AgentId, answer: ActionMsg, n_actions: int, episodes_begun: int,
                   running: tuple[int, int] | None, requested: int, pending: DecisionRequest | None,
                   answered_by_fallback: Container[int] = (), waiting: Container[int] = ()) -> Refusal | None:
    """Why `answer`, received on `agent`'s answer topic, cannot be applied; None when it can.

    episodes_begun: episodes started so far; running: (episode, seed) of the running episode, None between
    episodes; requested: its ks requested so far are those below it (the decisions applied, and `waiting`);
    pending: the agent's decision waited for (None: none is); answered_by_fallback: the running episode's decisions
    (k) that the fallback policy answered; waiting: the ks requested and not applied yet (one; several when sim time
    runs on while an answer is late, applied then not in the order of their ks)."""
    uid = f"run {answer.run} episode {answer.episode} seed {answer.seed} k {answer.k}"
    if answer.agent != agent:
        return "unknown", f"answer names agent {AGENT_NAMES[answer.agent]} on the topic of {AGENT_NAMES[agent]}"
    if answer.episode < (running[0] if running is not None else episodes_begun):
        return "stale", f"answer for {uid} belongs to an earlier episode"
    if running is None or (answer.episode, answer.seed) != running:
        return "unknown", f"answer for {uid} matches no running episode"
    if answer.k < requested and answer.k not in waiting:
        if answer.k in answered_by_fallback:
            return "stale", f"answer for {uid} came too late: the fallback policy answered decision {answer.k}"
        return DUPLICATE, f"answer for {uid}: decision {answer.k} was already applied"
    if pending is None or answer.k != pending.k or pending.agent != agent:
        return "unknown", f"answer for {uid}: no such decision was requested from {AGENT_NAMES[agent]}"
    if answer.action >= n_actions:
        return "out_of_range", f"answer for {uid}: action {answer.action} is outside 0..{n_actions - 1}"
    if not pending.mask[answer.action]:
        return "masked", f"answer for {uid}: action {answer.action} is masked out (not legal now)"
    return None

"""The simulator node's decision traces (`trace_dir`), without ROS: one file per episode in the format of
../shared/vectors (aope_sim_node.sim.traces), written from the very messages the node sent — what a recording of
them would give — so that a trace of a ROS run is compared with the reference traces as it is."""

from __future__ import annotations

from pathlib import Path

from aope_interfaces_py.codec import DecisionAppliedMsg, DecisionRequestMsg, decode_serialized
from aope_sim_node.sim.contract import EpisodeEnd
from aope_sim_node.sim.traces import TraceWriter

__all__ = ["EpisodeTrace", "policies_label", "trace_file_name"]


def trace_file_name(orders: str, seed: int, policy: str) -> str:
    """'<orders>_seed<S>_<policy>.jsonl.gz' as in ../shared/vectors (unsafe characters become '_')."""
    safe = "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in f"{Path(orders).stem}_seed{seed}_{policy}")
    return f"{safe}.jsonl.gz"


def policies_label(policies: dict[str, str]) -> str:
    """A trace header's policy when the launcher gave none: the common id, else 'fr=…,pc=…,pr1=…,pr2=…'."""
    ids = set(policies.values())
    if len(ids) == 1:
        return ids.pop()
    return ",".join(f"{name.lower()}={policy_id}" for name, policy_id in policies.items())


class EpisodeTrace:
    """The trace of one episode in `directory`, named by trace_file_name; `label` '' names the policy by the
    policies' ids (policies_label)."""

    def __init__(self, directory: str | Path, orders: str, seed: int, label: str, policies: dict[str, str]) -> None:
        label = label or policies_label(policies)
        self._writer = TraceWriter(Path(directory) / trace_file_name(orders, seed, label), dataset=orders, seed=seed,
                                   policy=label)

    def decision(self, request: bytes, applied: bytes) -> None:
        """One decision, from the request sent for it and the decision-applied message (CDR bytes)."""
        asked = decode_serialized(request, DecisionRequestMsg)
        done = decode_serialized(applied, DecisionAppliedMsg)
        self._writer.decision(done.agent, done.frame, done.action, asked.mask, asked.actor_input(), done.global_state)

    def end(self, end: EpisodeEnd) -> None:
        """The episode's end: the trace is complete and closed."""
        self._writer.end(end.t_end, end.makespan_s, end.decisions)
        self._writer.close()

    def discard(self) -> None:
        """Close an unfinished trace (TraceWriter discards it)."""
        self._writer.close()

"""The recorder's DecisionStamper (compiled core) against the stamp rule of stamps.decision_ticks, on real
codec messages: requests, answers and applied decisions of interleaved episodes, late answers, messages it must
leave to the caller, and the per-size blocks it hands to the bag writer."""

from __future__ import annotations

import numpy as np
import pytest

from aope_interfaces_py import codec
from aope_interfaces_py.agents import OBS_DIMS, AgentId
from aope_interfaces_py.wire_layout import LayoutCache
from aope_sim_node.recording.stamps import DecisionStamper, decision_ticks
from aope_sim_node.sim import compiled

RUN = 3
N_ACTIONS = 5


def _request(episode: int, k: int, agent: AgentId, frame: int) -> bytes:
    return codec.encode_serialized(codec.DecisionRequestMsg(
        run=RUN, episode=episode, seed=100 + episode, k=k, agent=agent,
        conveyor=1 if agent == AgentId.PC else codec.NO_CONVEYOR, frame=frame, attempt=0,
        observation=np.linspace(0.0, 1.0, OBS_DIMS[agent]), mask=np.array([1, 0, 1, 1, 0], np.int8)))


def _answer(episode: int, k: int, agent: AgentId, policy: str = "random:0") -> bytes:
    return codec.encode_serialized(codec.ActionMsg(run=RUN, episode=episode, seed=100 + episode, k=k, agent=agent,
                                                   action=2, log_prob=-1.5, policy=policy))


def _applied(episode: int, k: int, agent: AgentId, frame: int) -> bytes:
    return codec.encode_serialized(codec.DecisionAppliedMsg(
        run=RUN, episode=episode, seed=100 + episode, k=k, agent=agent,
        conveyor=1 if agent == AgentId.PC else codec.NO_CONVEYOR, frame=frame, applied_frame=frame, action=2,
        log_prob=-1.5,
        global_state=np.arange(9.0), policy="random:0"))


def _decisions(episode: int, n: int, rng: np.random.Generator) -> list[tuple[int, int, AgentId, int]]:
    """(episode, k, agent, frame): FR's four reset decisions first (frames 0..3), then random agents."""
    agents = [AgentId.FR] * 4 + [AgentId(a) for a in rng.integers(0, 4, n - 4)]
    frames = list(range(4)) + sorted(rng.integers(4, 500, n - 4).tolist())
    return [(episode, k, agent, frame) for k, (agent, frame) in enumerate(zip(agents, frames))]


def test_requests_answers_and_applied_decisions_get_their_decisions_tick() -> None:
    rng = np.random.default_rng(5)
    decisions = _decisions(0, 30, rng) + _decisions(1, 30, rng)
    stamper = DecisionStamper(LayoutCache())
    expected = decision_ticks(*(np.array([d[i] for d in decisions]) for i in (2, 1, 3)))

    requests = stamper.stamp([_request(*d) for d in decisions])
    answers = stamper.stamp([_answer(*d[:3]) for d in decisions])
    applied = stamper.stamp([_applied(*d) for d in decisions])
    for stamped in (requests, answers, applied):
        assert stamped.unstamped == []
        assert stamped.ticks.tolist() == expected.tolist()
        assert stamped.uid_runs == [((RUN, 0, 100), 30), ((RUN, 1, 101), 30)]
    assert expected[:4].tolist() == [0, 0, 0, 0] and expected[4] > 0  # FR's reset decisions happen at tick 0

    # an answer taken after its decision_applied (the two come from two publishers) still gets its decision's tick
    late = stamper.stamp([_answer(0, 7, decisions[7][2])])
    assert late.ticks.tolist() == [expected[7]] and late.unstamped == [] and late.uid_runs == [((RUN, 0, 100), 1)]
    stray = stamper.stamp([_answer(0, 99, AgentId.PC)])  # to a request never seen: no tick
    assert stray.ticks.tolist() == [-1] and stray.uid_runs == [((RUN, 0, 100), 1)]


def test_the_recently_applied_decisions_are_bounded() -> None:
    stamper = DecisionStamper(LayoutCache())
    generation = compiled.DecisionStamper.APPLIED_GENERATION
    first = [(0, k, AgentId.PR1, 10 + k) for k in range(4, 8)]
    stamper.stamp([_request(*d) for d in first] + [_applied(*d) for d in first])
    later = [(1, k, AgentId.PR2, k) for k in range(4, 4 + 2 * generation)]
    stamper.stamp([_applied(*d) for d in later])  # two generations more: the first ones are forgotten
    assert stamper.stamp([_answer(*d[:3]) for d in first]).ticks.tolist() == [-1] * 4
    assert stamper.stamp([_answer(*later[-1][:3])]).ticks.tolist() == [later[-1][3]]


def test_messages_it_cannot_stamp_are_left_to_the_caller_and_still_in_the_blocks() -> None:
    stamper = DecisionStamper(LayoutCache())
    announcement = codec.encode_serialized(codec.ReadyMsg(pid=1, role="recorder", node="/aope/recorder"))
    request = _request(0, 4, AgentId.PC, 40)
    other_version = bytearray(request)
    version_at = request.index(np.float64(codec.WIRE_VERSION).tobytes())  # the first value
    other_version[version_at : version_at + 8] = np.float64(codec.WIRE_VERSION + 1).tobytes()
    messages = [b"\x00\x01\x00\x00garbage", announcement, request, bytes(other_version), request]
    stamped = stamper.stamp(messages)
    assert stamped.unstamped == [0, 1, 3]
    assert stamped.ticks.tolist() == [-1, -1, 40, -1, 40]
    assert stamped.uid_runs == [((RUN, 0, 100), 2)]
    # every message is in exactly one block of its size, bytes unchanged, in order of appearance
    rows = np.concatenate([block_rows for _, block_rows in stamped.blocks])
    assert sorted(rows.tolist()) == list(range(len(messages)))
    for payloads, block_rows in stamped.blocks:
        for payload, row in zip(payloads, block_rows):
            assert payload.tobytes() == messages[row]
    assert [int(block_rows[0]) for _, block_rows in stamped.blocks] == [0, 1, 2]


def test_a_new_layout_of_a_known_size_is_learnt() -> None:
    """Answers whose policy labels differ but not in length share a size, not a layout."""
    stamper = DecisionStamper(LayoutCache())
    stamper.stamp([_request(0, 5, AgentId.PR1, 77)])
    first, second = _answer(0, 5, AgentId.PR1, "random:0"), _answer(0, 5, AgentId.PR1, "random:1")
    assert len(first) == len(second)
    stamped = stamper.stamp([first, second])
    assert stamped.ticks.tolist() == [77, 77] and stamped.unstamped == [] and len(stamped.blocks) == 1


@pytest.mark.parametrize("bad", ["version", "values"])
def test_a_layout_the_codec_refuses_is_never_learnt(bad: str) -> None:
    request = bytearray(_request(0, 5, AgentId.FR, 12))
    if bad == "version":  # the wire version of the only message of the layout
        at = bytes(request).index(np.float64(codec.WIRE_VERSION).tobytes())
        request[at : at + 8] = np.float64(codec.WIRE_VERSION + 1).tobytes()
    else:  # a mask entry that is not 0/1
        at = bytes(request).rindex(np.float64(1.0).tobytes(), 0, len(request) - 8)
        request[at : at + 8] = np.float64(7.0).tobytes()
    stamped = DecisionStamper(LayoutCache()).stamp([bytes(request)])
    assert stamped.unstamped == [0] and stamped.ticks.tolist() == [-1] and stamped.uid_runs == []


def test_damaged_messages_never_break_the_burst() -> None:
    """Bytes from the network: flipped, cut or padded copies of real messages are stamped or left to the caller,
    and every message still comes back unchanged in its block."""
    rng = np.random.default_rng(11)
    originals = [make(0, k, AgentId(k % 4), *([10 * k] if make is not _answer else []))
                 for k in range(4, 24) for make in (_request, _answer, _applied)]
    stamper = DecisionStamper(LayoutCache())
    for _ in range(300):
        burst = []
        for index in rng.integers(0, len(originals), 12):
            message = bytearray(originals[index])
            damage = rng.integers(0, 4)
            if damage == 1:
                message[rng.integers(0, len(message))] ^= 1 << int(rng.integers(0, 8))
            elif damage == 2:
                message = message[: rng.integers(0, len(message))]
            elif damage == 3:
                message += bytes(int(rng.integers(1, 16)))
            burst.append(bytes(message))
        stamped = stamper.stamp(burst)
        returned = {int(row): payload.tobytes() for payloads, rows in stamped.blocks
                    for payload, row in zip(payloads, rows)}
        assert returned == dict(enumerate(burst))
        assert all(stamped.ticks[row] == -1 for row in stamped.unstamped)

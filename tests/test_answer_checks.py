"""The simulator node's checks without ROS: which answers it applies (aope_sim_node.episode.answers) and when its
start-up handshake lets the first episode start (aope_sim_node.episode.handshake)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aope_agents.policies.announcement import OrderFacts, policy_info
from aope_agents.policies.registry import resolve
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.topics import Topics
from aope_sim_node.episode.answers import answer_refusal, undecodable
from aope_sim_node.episode.handshake import StartupHandshake
from aope_sim_node.sim.contract import DecisionRequest
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.simulator import Simulator

RUN, EPISODE, SEED = 4, 2, 11


@pytest.fixture(scope="module")
def orders() -> OrderSet:
    return load_orders("generated:low-mix:3")


@pytest.fixture(scope="module")
def pending(orders: OrderSet) -> DecisionRequest:
    """FR's first decision of an episode, with an action masked out."""
    request = Simulator(orders).reset(SEED)
    assert isinstance(request, DecisionRequest) and request.agent == AgentId.FR
    mask = request.mask.copy()
    mask[1] = 0
    return dataclasses.replace(request, mask=mask)


def _answer(**changes: object) -> codec.ActionMsg:
    fields = {"run": RUN, "episode": EPISODE, "seed": SEED, "k": 0, "agent": AgentId.FR, "action": 0,
              "log_prob": 0.0, "policy": "first-valid"} | changes
    return codec.ActionMsg(**fields)


@pytest.mark.parametrize("answer, running, applied, reason, says", [
    (_answer(), (EPISODE, SEED), 0, None, None),
    (_answer(agent=AgentId.PC), (EPISODE, SEED), 0, "unknown", "names agent PC on the topic of FR"),
    (_answer(episode=EPISODE - 1), (EPISODE, SEED), 0, "stale", "earlier episode"),
    (_answer(), None, 0, "stale", "earlier episode"),  # between episodes: the episode has ended
    (_answer(episode=EPISODE + 1), None, 0, "unknown", "matches no running episode"),  # not begun
    (_answer(seed=SEED + 1), (EPISODE, SEED), 0, "unknown", "matches no running episode"),
    (_answer(k=0), (EPISODE, SEED), 1, "duplicate", "decision 0 was already applied"),
    (_answer(k=1), (EPISODE, SEED), 0, "unknown", "no such decision was requested from FR"),
    (_answer(action=99), (EPISODE, SEED), 0, "out_of_range", "action 99 is outside 0.."),
    (_answer(action=1), (EPISODE, SEED), 0, "masked", "action 1 is masked out"),
])
def test_an_answer_is_applied_only_to_the_pending_decision(orders, pending, answer, running, applied, reason, says):
    n_actions = Simulator(orders).dims.n_actions[AgentId.FR]
    refusal = answer_refusal(AgentId.FR, answer, n_actions, EPISODE + 1, running, applied, pending)
    if reason is None:
        assert refusal is None
    else:
        assert refusal is not None and refusal[0] == reason and says in refusal[1], refusal


def test_with_several_decisions_waiting_a_late_k_is_applied_and_an_applied_one_is_a_duplicate(orders, pending):
    """Sim time running on while an answer is late: FR's k 0 waits while k 1 (another agent's) was applied."""
    n_actions = Simulator(orders).dims.n_actions[AgentId.FR]
    assert answer_refusal(AgentId.FR, _answer(k=0), n_actions, EPISODE + 1, (EPISODE, SEED), 3, pending,
                          waiting={0, 2}) is None
    duplicate = answer_refusal(AgentId.FR, _answer(k=1), n_actions, EPISODE + 1, (EPISODE, SEED), 3, pending,
                               waiting={0, 2})
    assert duplicate is not None and duplicate[0] == "duplicate", duplicate


def test_no_pending_decision_refuses_every_answer(pending):
    assert answer_refusal(AgentId.FR, _answer(), 50, EPISODE + 1, (EPISODE, SEED), 0, None)[0] == "unknown"


def test_an_undecodable_answer_is_malformed_or_nan():
    payload = bytearray(codec.encode_serialized(_answer(log_prob=1.5)))
    at = payload.rfind(np.float64(1.5).tobytes())
    payload[at: at + 8] = np.float64(np.nan).tobytes()
    with pytest.raises(codec.CodecError) as nan:
        codec.decode_serialized(bytes(payload), codec.ActionMsg)
    assert undecodable(nan.value)[0] == "nan"
    with pytest.raises(codec.CodecError) as cut:
        codec.decode_serialized(bytes(payload[:20]), codec.ActionMsg)
    assert undecodable(cut.value) == ("malformed", str(cut.value))


class _Lines:
    """The handshake's log, kept as lines."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def info(self, message: str) -> None:
        self.lines.append(f"info: {message}")

    def warn(self, message: str) -> None:
        self.lines.append(f"warn: {message}")


def _handshake(orders: OrderSet, wait_for_recorder: bool = False) -> tuple[StartupHandshake, _Lines]:
    log = _Lines()
    return StartupHandshake(Topics(""), orders, Simulator(orders).dims.n_actions, wait_for_recorder, 10.0, log), log


def all_matched(recorders: dict[int, str]) -> list[str]:
    return []


def _announcement(orders: OrderSet, agent: AgentId) -> codec.PolicyInfoMsg:
    return policy_info(RUN, agent, resolve("first-valid")[agent], OrderFacts(orders))


def test_the_first_episode_waits_for_four_fitting_announcements(orders):
    handshake, _ = _handshake(orders)
    no_recorders = lambda: (set(), 0)  # noqa: E731
    other = load_orders("generated:low-mix:4")
    problem, _ = handshake.announced(AgentId.PC, _announcement(other, AgentId.PC))
    assert "the agent runs orders 'generated:low-mix:4'" in problem
    assert handshake.announced(AgentId.PR1, _announcement(orders, AgentId.PR2))[0] == (
        "it names agent PR2 on the topic of PR1")
    for agent in (AgentId.FR, AgentId.PR1, AgentId.PR2):
        assert handshake.announced(agent, _announcement(orders, agent)) == ("", None)
    assert not handshake.ready(0.0, no_recorders, all_matched)
    message = handshake.missing_message(30.0)
    assert message.startswith("no policy announcement from PC within 30.0 s (topics /aope/pc/policy_info); refused: "
                              "PC: the agent runs orders") and "PR1" not in message.split("refused")[1]
    first = _announcement(orders, AgentId.PC)
    assert handshake.announced(AgentId.PC, first) == ("", None)
    assert handshake.ready(0.0, no_recorders, all_matched)
    assert handshake.announced(AgentId.PC, first) == ("", first)  # a re-announcement: the previous one comes back


def test_a_running_recorder_is_waited_for_until_its_timeout(orders):
    handshake, log = _handshake(orders)
    for agent in AgentId:
        handshake.announced(agent, _announcement(orders, agent))
    one_running = lambda: ({4321}, 1)  # noqa: E731
    assert not handshake.ready(100.0, one_running, all_matched)
    assert log.lines == ["info: /aope/recorder/ready: waiting up to 10.0 s for 1 recorder(s) (pid 4321) running "
                         "already to announce that they are ready"]
    assert not handshake.ready(110.0, one_running, all_matched)
    assert handshake.ready(110.5, one_running, all_matched) and log.lines[-1].startswith("warn: /aope/recorder/ready: 1 "
                                                                           "recorder(s) (pid 4321) did not announce")
    waiting, _ = _handshake(orders)
    for agent in AgentId:
        waiting.announced(agent, _announcement(orders, agent))
    assert not waiting.ready(100.0, one_running, all_matched)
    waiting.recorder_ready(codec.ReadyMsg(pid=4321, role="recorder", node="aope_recorder"))
    assert waiting.ready(100.1, one_running, all_matched)
    two_running = lambda: ({4321, 5432}, 2)  # noqa: E731 - a serving simulator's next episode, a recorder later
    assert not waiting.ready(500.0, two_running, all_matched) and not waiting.ready(510.0, two_running, all_matched)
    assert waiting.ready(510.5, two_running, all_matched)  # its own whole timeout, not the first wait's


def test_a_ready_recorder_is_waited_for_until_our_publishers_matched_it(orders):
    handshake, log = _handshake(orders)
    for agent in AgentId:
        handshake.announced(agent, _announcement(orders, agent))
    handshake.recorder_ready(codec.ReadyMsg(pid=4321, role="recorder", node="/aope_recorder"))
    one_ready = lambda: ({4321}, 1)  # noqa: E731
    asked: list[dict[int, str]] = []

    def unmatched(recorders: dict[int, str]) -> list[str]:
        asked.append(recorders)
        return ["/aope/sim/episode_start"] if len(asked) == 1 else []

    assert not handshake.ready(0.0, one_ready, unmatched)
    assert log.lines == ["info: /aope/recorder/ready: waiting up to 10.0 s for the publishers of "
                         "/aope/sim/episode_start to match the subscriptions of recorder(s) /aope_recorder"]
    assert handshake.ready(0.5, one_ready, unmatched) and handshake.ready(1.0, one_ready, unmatched)
    assert asked == [{4321: "/aope_recorder"}] * 2  # a recorder once matched is not asked about again
    never, log = _handshake(orders)
    for agent in AgentId:
        never.announced(agent, _announcement(orders, agent))
    never.recorder_ready(codec.ReadyMsg(pid=4321, role="recorder", node="/aope_recorder"))
    assert not never.ready(0.0, one_ready, lambda recorders: ["/aope/sim/clock"])
    assert never.ready(10.5, one_ready, lambda recorders: ["/aope/sim/clock"])
    assert log.lines[-1] == ("warn: /aope/recorder/ready: the publishers of /aope/sim/clock did not match the ready "
                             "recorder(s) within 10.0 s: starting without them (their bags will lack the first "
                             "messages)")


def test_wait_for_recorder_needs_a_ready_announcement(orders):
    handshake, _ = _handshake(orders, wait_for_recorder=True)
    for agent in AgentId:
        handshake.announced(agent, _announcement(orders, agent))
    assert not handshake.ready(0.0, lambda: (set(), 0), all_matched)
    assert handshake.missing_message(5.0) == "no recorder announcement on /aope/recorder/ready"

"""The episode ledger and the simulator node's other ROS-free parts (aope_sim_node.episode), on real episodes of the
simulator: what the node counts while it runs an episode is what the headless collector writes for it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aope_agents.policies.registry import resolve
from aope_agents.rollout.episode import policy_request
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES, CLOCK_PERIOD_TICKS, AgentId
from aope_interfaces_py.topics import Topics
from aope_sim_node.episode.ledger import EpisodeLedger, start_facts
from aope_sim_node.episode.pacing import next_clock_tick, pace_wait_s, paced_start_s
from aope_sim_node.episode.side_channel import Progress, ResultsFollower, read_progress, write_progress
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.stamps import clock_ticks, decision_ticks
from aope_sim_node.sim.contract import DecisionRequest, EpisodeEnd
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_trainer.data.collector import EpisodeBagWriter

TOPICS = Topics("/cell")
POLICIES = {name: "first-valid" for name in AGENT_NAMES}


@pytest.fixture(scope="module")
def lm() -> OrderSet:
    return load_orders("generated:low-mix:3")


def _run_as_the_node_counts(orders: OrderSet, seed: int
                            ) -> tuple[EpisodeLedger, EpisodeEnd, list[int], list[tuple[int, int, int]]]:
    """One first-valid episode, counted message by message the way the simulator node publishes and receives:
    the start, per decision its request, the agent's answer, the /clock ticks on the way (to the physical tick)
    and the applied decision. Also returns the /clock ticks and each decision's (agent, k, frame)."""
    sim, policy = Simulator(orders), resolve("first-valid")
    ledger = EpisodeLedger(TOPICS, 7, 2, seed)
    ledger.published[TOPICS.episode_start] += 1
    clocks: list[int] = []
    decisions = []

    def clock_to(target: int) -> None:
        while True:
            tick = next_clock_tick(clocks[-1] if clocks else -1, target)
            clocks.append(tick)
            ledger.published[TOPICS.clock] += 1
            if tick == target:
                return

    step: DecisionRequest | EpisodeEnd = sim.reset(seed)
    while isinstance(step, DecisionRequest):
        decisions.append((int(step.agent), step.k, step.frame))
        ledger.published[TOPICS.request(step.agent)] += 1
        clock_to(sim.tick)
        ledger.received[TOPICS.action(step.agent)] += 1
        action, _ = policy[step.agent].act(policy_request(sim, step, False, False))
        step = sim.step(action)
        ledger.published[TOPICS.applied] += 1
    clock_to(step.t_end)
    return ledger, step, clocks, decisions


def test_the_node_counts_what_the_collector_writes(lm: OrderSet, tmp_path: Path) -> None:
    counted, end, clocks, decisions = _run_as_the_node_counts(lm, 5)
    expected = EpisodeLedger.lockstep(TOPICS, 7, 2, end, len(clocks)).end_message(end)
    assert counted.end_message(end) == expected
    # the collector's /clock rule, from the decisions' (agent, k, frame), gives the node's clocks
    agents, ks, frames = (np.asarray(column) for column in zip(*decisions))
    assert clock_ticks(np.append(decision_ticks(agents, ks, frames), end.t_end)).tolist() == clocks
    # and its episode end is the same message, byte for byte
    with BagFileWriter(tmp_path / "b.mcap") as bag:
        written = EpisodeBagWriter(bag, lm, TOPICS, 7, "cpp").episode_end(2, 5, end.t_end, end.decisions, len(clocks))
    assert codec.encode_serialized(written) == codec.encode_serialized(expected)


def test_the_end_message_counts_itself_and_keeps_the_key_order(lm: OrderSet) -> None:
    end = EpisodeEnd(9, 33529, {"FR": 4, "PC": 10, "PR1": 11, "PR2": 12})
    ledger = EpisodeLedger.lockstep(TOPICS, 1, 0, end, 40)
    ledger.rejected["masked"] += 2
    ledger.duplicates, ledger.resent = 1, 3
    message = ledger.end_message(end)
    assert list(message.published) == [*(TOPICS.request(a) for a in AgentId), TOPICS.applied, TOPICS.episode_start,
                                       TOPICS.episode_end, TOPICS.clock]
    assert list(message.published.values()) == [4, 10, 11, 12, 37, 1, 1, 40]
    assert message.received == {TOPICS.action(a): n for a, n in zip(AgentId, (4, 10, 11, 12))}
    assert message.rejected == dict.fromkeys(codec.REJECT_REASONS, 0) | {"masked": 2}
    assert (message.duplicates, message.resent, message.makespan_s) == (1, 3, 3352.9)
    assert ledger.published[TOPICS.episode_end] == 0  # asking for the message twice counts it once
    assert codec.decode_serialized(codec.encode_serialized(ledger.end_message(end)), codec.EpisodeEndMsg) == message


def test_the_start_message_says_what_the_episode_runs_on(lm: OrderSet) -> None:
    policies = {"PR2": "S2", "FR": "F3", "PR1": "R4", "PC": "random:1"}  # any order: sent in agent order
    start = EpisodeLedger(TOPICS, 3, 1, 8).start_message(start_facts(lm, "python"), policies)
    assert (start.run, start.episode, start.seed, start.backend) == (3, 1, 8, "python")
    assert (start.orders, start.orders_sha256, start.n_orders, start.t_ofs) == (lm.name, lm.sha256, lm.n_orders,
                                                                                 lm.t_ofs)
    assert list(start.policies.items()) == [("FR", "F3"), ("PC", "random:1"), ("PR1", "R4"), ("PR2", "S2")]


def test_clock_ticks_and_pacing() -> None:
    assert next_clock_tick(-1, 500) == 500  # the episode's first clock: the target itself
    assert [next_clock_tick(t, 250) for t in (0, 150, 200)] == [CLOCK_PERIOD_TICKS, 250, 250]
    assert pace_wait_s(100.0, 50, 0.0, 100.0) == 0.0  # no real-time factor: never waits
    assert pace_wait_s(100.0, 50, 2.0, 100.0) == pytest.approx(2.5)  # 5 sim s at 2× real time
    assert pace_wait_s(100.0, 50, 2.0, 102.4999) == 0.0  # due within half a millisecond: now
    assert paced_start_s(200, 4.0, 50.0) == pytest.approx(45.0)  # 20 sim s at 4×: as if started 5 s ago
    assert paced_start_s(-1, 4.0, 50.0) == 50.0


def test_the_side_channel_files(tmp_path: Path) -> None:
    progress = tmp_path / "progress.json"
    assert read_progress(progress) is None
    write_progress(progress, Progress(2, 17, 120.5, 3.25))
    assert read_progress(progress) == Progress(2, 17, 120.5, 3.25)
    assert not list(tmp_path.glob("*.partial"))
    results = tmp_path / "results.jsonl"
    follower = ResultsFollower(results)
    assert follower.poll() == []
    with results.open("w") as stream:
        stream.write(json.dumps({"episode": 0}) + "\n" + '{"episode": ')  # the second line still being written
    assert follower.poll() == [{"episode": 0}]
    with results.open("a") as stream:
        stream.write("1}\n")
    assert follower.poll() == [{"episode": 1}] and follower.results == [{"episode": 0}, {"episode": 1}]

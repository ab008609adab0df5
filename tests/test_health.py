"""The rules of a node's health report and of launch's restarts, without ROS nodes (issue 20 items 2 and 3): the
latency percentiles look 10 s back, the level says ERROR while the simulator waits too long and WARN while troubles
grow, the simulator's counts cover the run, the report reads back through the one DiagnosticArray builder, and
restarts back off and stop at their limit; a file cut short is recovered into one an indexed read takes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aope_agents.deploy.respawn import RESPAWN_STABLE_S, Respawns
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.diagnostics import Level, diagnostic_array, read_statuses
from aope_interfaces_py.health import HEALTH_KEYS, LatencyWindow, NodeHealth
from aope_interfaces_py.param_fields import EXIT_CONFIG
from aope_interfaces_py.topics import Topics
from aope_sim_node.episode.health import SimHealth
from aope_sim_node.episode.ledger import EpisodeLedger
from aope_sim_node.recording.bag_reader import BagCorruptError, read_mcap
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.recovery import RECOVERED_METADATA, recover_bag
from aope_sim_node.recording.rosbag2_metadata import OfferedQos, TopicSpec


def test_the_latency_percentiles_are_of_the_last_10_s() -> None:
    health = NodeHealth("/aope/pc", run=7)
    for taken_s in np.linspace(0.0, 4.0, 50):
        health.latencies_ms.append(100.0, float(taken_s))  # old: out of the window at 16 s
    for taken_s in np.linspace(8.0, 15.0, 50):
        health.latencies_ms.append(1.0, float(taken_s))
    health.decisions = 100
    status = health.status(16.0, "F3")
    assert status.values["latency_p50_ms"] == "1.000" and status.values["latency_p99_ms"] == "1.000"
    assert list(status.values) == [key for key in HEALTH_KEYS if key != "fallback"]  # an agent has no fallbacks
    assert (status.values["run"], status.values["policy"], status.values["decisions"]) == ("7", "F3", "100")
    assert health.latencies_ms.count == 100 and health.latencies_ms.max == 100.0


def test_a_ring_keeps_the_last_samples_only() -> None:
    window = LatencyWindow(4)
    for value in range(10):
        window.append(float(value), float(value))
    assert sorted(window.recent().tolist()) == [6.0, 7.0, 8.0, 9.0]
    assert sorted(window.recent(since_s=8.0).tolist()) == [8.0, 9.0]


def test_the_level_warns_while_troubles_grow_and_errs_while_stuck() -> None:
    health = NodeHealth("/aope/pc")
    assert health.status(0.0).level is Level.OK
    health.rejected += 2
    warned = health.status(1.0)
    assert warned.level is Level.WARN and warned.message.startswith("2 rejected, re-sent or fallback")
    assert health.status(10.5).level is Level.WARN  # 2 more than 10 s before
    assert health.status(11.5).level is Level.OK  # none in the last 10 s
    stuck = health.status(12.0, stuck="waiting 3.0 s for PC's answer", trouble="3 messages lost")
    assert stuck.level is Level.ERROR and stuck.message == "waiting 3.0 s for PC's answer"
    troubled = health.status(12.5, trouble="3 messages lost")
    assert troubled.level is Level.WARN and troubled.message == "3 messages lost"


def test_the_simulator_counts_the_run_and_names_the_decision_it_waits_for() -> None:
    topics = Topics("")
    health = SimHealth("/aope/sim", run=3, answer_timeout_s=1.0)
    first = EpisodeLedger(topics, 3, 0, 1)
    first.resent, first.rejected["stale"] = 2, 1
    health.episode_ended(first, applied=600)
    running = EpisodeLedger(topics, 3, 1, 2)
    running.resent = 1
    health.round_trip(0.5, 100.0)
    status = health.status(100.5, (running, 40), {"FR": "F3", "PC": "P7"}, (AgentId.PC, 40, 0.4))
    assert status.level is Level.WARN
    values = status.values
    assert (values["decisions"], values["rejected"], values["resent"], values["policy"]) == ("640", "1", "3",
                                                                                               "FR=F3,PC=P7")
    # the fallback counts come from the ledger's accessor (zeros until the fallback lands), per agent and in all
    assert values["fallback"] == "0" and [values[f"fallback.{name}"] for name in ("FR", "PC", "PR1", "PR2")] == [
        "0"] * 4
    assert values["latency_p50_ms"] == "0.500" and values["restarts"] == "0"
    stuck = health.status(101.0, (running, 40), {}, (AgentId.PC, 40, 1.5))
    assert stuck.level is Level.ERROR and stuck.message == "waiting 1.5 s for PC's answer to decision 40"


def test_a_health_report_reads_back_as_built() -> None:
    status = NodeHealth("/aope/fr", run=1, restarts=2).status(5.0, "R4")
    stamp, [back] = read_statuses(diagnostic_array(1_700_000_000_123_456_789, [status]))
    assert stamp == 1_700_000_000_123_456_789 and back == status and back.hardware_id.startswith("pid ")


def test_restarts_back_off_and_stop_at_their_limit() -> None:
    respawns = Respawns(limit=5, launched_s=100.0)
    lines = [respawns.schedule("pc", -9, False, "launch: aope-pc killed by SIGKILL", 110.0 + n) for n in range(5)]
    assert [line.split("restarting it in ")[1] for line in lines if line] == [
        "0.5 s (restart 1 of 5)", "1 s (restart 2 of 5)", "2 s (restart 3 of 5)", "4 s (restart 4 of 5)",
        "4 s (restart 5 of 5)"]
    assert respawns.schedule("pc", -9, False, "again", 120.0) is None  # no restart left
    assert respawns.waiting("pc") and respawns.due(113.0) == [] and respawns.due(118.0) == ["pc"]
    assert not respawns.waiting("pc")
    assert respawns.schedule("fr", EXIT_CONFIG, False, "bad parameter", 0.0) is None  # it would fail again
    assert respawns.schedule("fr", 1, True, "the fork server ended", 0.0) is None  # nothing left to start it
    assert [(r["node"], r["restart"], r["at_s"]) for r in respawns.summary()][:2] == [("pc", 1, 10.0), ("pc", 2, 11.0)]


def test_the_backoff_starts_again_once_a_node_ran_for_a_while() -> None:
    respawns = Respawns(limit=5, launched_s=0.0)

    def restart_in(now_s: float) -> str:
        line = respawns.schedule("pr1", -9, False, "killed", now_s)
        assert line is not None and respawns.due(now_s + 10.0) == ["pr1"]
        return line.split("restarting it in ")[1].split(" s ")[0]

    assert [restart_in(t) for t in (0.0, 11.0, 22.0)] == ["0.5", "1", "2"]  # each soon after its restart
    assert restart_in(32.0 + RESPAWN_STABLE_S) == "0.5"  # up RESPAWN_STABLE_S since its last restart
    assert restart_in(43.0 + RESPAWN_STABLE_S) == "1" and respawns.counts["pr1"] == 5  # the limit counts them all


@pytest.mark.parametrize("cut", [0.5, 0.0])
def test_a_file_cut_short_is_recovered_into_a_whole_one(tmp_path: Path, cut: float) -> None:
    bag = tmp_path / "bag"
    topic = TopicSpec("/aope/x", "std_msgs/msg/Float64MultiArray", OfferedQos(depth=1))
    path = bag / "bag_0.mcap"
    with BagFileWriter(path, chunk_bytes=4096) as writer:
        channel = writer.add_topic(topic)
        for start in range(0, 400, 40):
            writer.write_block(channel, np.arange(start, start + 40), np.arange(start, start + 40),
                               np.full((40, 64), start // 40, np.uint8))
            writer.flush()
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * cut)])  # a recorder killed mid-file (or before its header was out)
    with pytest.raises(BagCorruptError):
        read_mcap(path)
    [info] = recover_bag(bag, {topic.name: topic}, None, zstd_level=1)
    recovered = read_mcap(path)
    kept = recovered.message_counts().get(topic.name, 0)
    assert info.path == "bag_0.mcap" and info.message_count == kept and (0 < kept < 400 if cut else kept == 0)
    assert RECOVERED_METADATA in recovered.metadata and recovered.metadata[RECOVERED_METADATA]["damage"]
    assert recover_bag(bag, {topic.name: topic}, None, zstd_level=1) == [info]  # a whole file is left as it is

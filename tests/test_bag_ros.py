"""Recording a real ROS deployment, with the recorder in the simulator's process (launch.sh's default) and as a
process of its own: each bag is complete (no loss, checked against the simulator's counts), readable by rosbags
and mcap_ros2 alike, and holds the messages of a headless collection with the same seeds and policies, with the
same stamps (the per-episode topics; announcements differ); the two recorders' bags are equal, stamps included.
record.sh finishes its file cleanly on SIGTERM, and so does the composed recorder when the deployment is
stopped."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from aope_agents.policies.registry import resolve
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.bag_reader import read_bag, read_mcap
from aope_sim_node.recording.wire_blocks import decode_block
from aope_interfaces_py.domain import claim_domain_id
from aope_trainer.bench.bench_mcap import run_ros_episodes
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import read_dataset
from tests.test_bag_conformance import independent_readings

pytestmark = pytest.mark.ros

POLICY = "fr=F3,pc=random:2,pr1=R4,pr2=S2"
SEEDS = [4, 5]
ROOT = Path(__file__).resolve().parents[1]


RECORDERS = ("composed", "standalone")


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The bags of one headless collection and of one ROS run per recorder, same seeds and policies."""
    work = tmp_path_factory.mktemp("ros")
    for recorder in RECORDERS:
        run = run_ros_episodes("LM", POLICY, SEEDS[0], len(SEEDS), work / recorder, record=work / f"{recorder}_bag",
                               recorder=recorder)
        assert run.exit_code == 0 and len(run.episodes) == len(SEEDS), run.log_dir
    with Collector(CollectorConfig(orders="LM", lockstep=2)) as collector:
        collector.collect(resolve(POLICY), SEEDS, work / "headless_bag")
    return {name: work / f"{name}_bag" for name in (*RECORDERS, "headless")}


def _contents(path: Path, skip: set[str]) -> dict[str, Counter]:
    """Per topic, the multiset of message contents (layout and values; the clock's value), stamps left out."""
    contents: dict[str, Counter] = {}
    for file in read_bag(path):
        for channel_id, channel in file.channels.items():
            if channel.topic in skip:
                continue
            counter = contents.setdefault(channel.topic, Counter())
            for block in file.blocks.get(channel_id, []):
                if file.topic_type(channel_id) == "rosgraph_msgs/msg/Clock":
                    counter.update(bytes(row[4:]) for row in block.payloads)
                    continue
                for group in decode_block(block.payloads):
                    counter.update((group.layout.dims, tuple(row)) for row in group.values.tolist())
    return contents


@pytest.mark.parametrize("recorder", RECORDERS)
def test_recording_is_complete_and_equals_the_headless_bag(bags: dict[str, Path], recorder: str) -> None:
    ros, headless = bags[recorder], bags["headless"]
    recorded = read_episodes(ros)
    assert [r.seed for r in recorded.episodes] == SEEDS
    assert all(r.complete for r in recorded.episodes), [r.problems for r in recorded.episodes]
    assert recorded.lost_messages() == 0
    assert recorded.recorder_reports() == [{"lost_messages": "0", "episodes_checked": str(len(SEEDS)),
                                           "episodes_unfinished": "0"}]
    ends = [r.end for r in recorded.episodes]
    if any(end.resent or end.duplicates for end in ends):
        pytest.fail(f"requests were re-sent during the test run (machine overloaded?): {ends}")
    topics = Topics("")
    # the nodes' health and the scene (empty: not paced) are the ROS run's own
    skip = {topics.recorder_ready, topics.diagnostics, topics.markers, topics.status}
    assert _contents(ros, skip) == _contents(headless, skip)
    # and the training view of both is the same
    from_ros, from_headless = read_dataset(ros), read_dataset(headless)
    for a, b in zip(from_ros.episodes, from_headless.episodes):
        assert a.uid == b.uid and a.t_end == b.t_end
        np.testing.assert_array_equal(a.joint.action, b.joint.action)
        np.testing.assert_array_equal(a.joint.global_state, b.joint.global_state)


def _stamped(path: Path, skip: set[str]) -> Counter:
    """The multiset of (topic, log time, publish time, CDR bytes) of a bag, read with the mcap library."""
    stamped: Counter = Counter()
    for file in sorted(path.glob("*.mcap")):
        with file.open("rb") as stream:
            for _, channel, message in make_reader(stream).iter_messages():
                if channel.topic not in skip:
                    stamped[channel.topic, message.log_time, message.publish_time, message.data] += 1
    return stamped


def test_the_composed_and_the_standalone_recorder_write_the_same_bag(bags: dict[str, Path]) -> None:
    """Same messages, same stamps: the in-process hand-over and the subscriptions give one recording."""
    # the ready announcements name the recorder's pid; the nodes' health is wall-clock stamped
    skip = {Topics("").recorder_ready, Topics("").diagnostics}
    composed, standalone = (_stamped(bags[name], skip) for name in RECORDERS)
    assert sum(composed.values()) > 0 and composed == standalone


@pytest.mark.parametrize("recorder", RECORDERS)
def test_the_recorders_stamps_equal_the_headless_ones(bags: dict[str, Path], recorder: str) -> None:
    """The recorder stamps what it receives (its DecisionStamper); the headless collector stamps what it
    simulated (stamps.stamps_ns of the decisions' ticks): every message of an episode gets the same stamps."""
    topics = Topics("")
    recorded, headless = (_stamped(bags[name], {t.name for t in topics.all()} - set(topics.per_episode()))
                          for name in (recorder, "headless"))
    assert sum(recorded.values()) > 0 and recorded == headless


@pytest.mark.parametrize("recorder", RECORDERS)
def test_independent_readers_agree_on_the_ros_bag(bags: dict[str, Path], recorder: str) -> None:
    ros = bags[recorder]
    ours, by_rosbags, by_mcap_ros2, rosbags_counts = independent_readings(ros)
    assert by_rosbags == ours and by_mcap_ros2 == ours
    assert rosbags_counts == {topic: n for topic, n in read_episodes(ros).topic_counts.items() if n}
    # stamps follow sim time (at most the last episode end), never the wall clock (but the nodes' health's)
    file = read_mcap(next(ros.glob("*.mcap")))
    health = file.channel_ids(Topics("").diagnostics)
    stamps = np.concatenate([block.log_times for channel_id, blocks in file.blocks.items() if channel_id not in health
                             for block in blocks])
    assert stamps.max() <= max(r.end.t_end for r in read_episodes(ros).episodes) * 100_000_000


def test_launch_record_gives_the_headless_episodes(tmp_path: Path) -> None:
    """The issue's check: launch.sh --episodes 3 --record DIR, then the reader, against headless collection."""
    out = tmp_path / "x"
    with claim_domain_id() as domain_id:
        environment = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "ROS_LOG_DIR": str(tmp_path / "log")}
        finished = subprocess.run([str(ROOT / "scripts" / "launch.sh"), "--episodes", "3", "--policy", "F3-P7-R4-S2",
                                   "--record", str(out), "--run-dir", str(tmp_path / "run")], env=environment,
                                  capture_output=True, text=True, timeout=180)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    recorded = read_dataset(out)
    assert [episode.seed for episode in recorded.episodes] == [1, 2, 3] and not recorded.skipped
    policies = read_episodes(out).episodes[0].start.policies
    with Collector(CollectorConfig(orders="LM", run=recorded.episodes[0].uid[0])) as collector:
        collector.collect(resolve(",".join(f"{k.lower()}={v}" for k, v in policies.items())), [1, 2, 3],
                          tmp_path / "headless")
    headless = read_dataset(tmp_path / "headless")
    for a, b in zip(recorded.episodes, headless.episodes, strict=True):
        assert a.uid == b.uid and a.t_end == b.t_end
        np.testing.assert_array_equal(a.joint.action, b.joint.action)
        np.testing.assert_array_equal(a.joint.frame, b.joint.frame)
        for agent, transitions in a.agents.items():
            np.testing.assert_array_equal(transitions.actor_input, b.agents[agent].actor_input)


def test_record_sh_finishes_the_file_on_sigterm(tmp_path: Path) -> None:
    out = tmp_path / "idle_bag"
    with claim_domain_id() as domain_id:
        environment = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "ROS_LOG_DIR": str(tmp_path / "log")}
        process = subprocess.Popen([str(ROOT / "scripts" / "record.sh"), str(out)], env=environment,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 30
            while not (out / f"{out.name}_0.mcap").exists() and process.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
            process.send_signal(signal.SIGTERM)
            output = process.communicate(timeout=30)[0].decode()
        finally:
            if process.poll() is None:
                process.kill()
    assert process.returncode == 0, output
    [file] = read_bag(out)
    assert file.damage is None and len(file.channels) == len(Topics("").all())
    assert "0 lost" in output

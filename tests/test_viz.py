"""launch.sh --viz-hz with real nodes: the markers and unit statuses recorded by --record, decoded with rosbags (not
our reader), show the simulator's snapshot and status events at their stamps; the episodes are those of a run
without them (the decisions, the bag's training view, no loss); and --foxglove serves them live on 127.0.0.1 only,
to a real WebSocket client."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import struct
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import websockets
from ros_support import ROOT, assert_same_trace, headless_trace, module_command, ros_environment, run_launch
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from aope_agents.policies.registry import resolve
from aope_interfaces_py.diagnostics import read_statuses
from aope_interfaces_py.topics import DIAGNOSTIC_ARRAY_TYPE, MARKER_ARRAY_TYPE, Topics
from aope_sim_node.episode.tracing import trace_file_name
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.sim.traces import read_trace
from aope_sim_node.viz.frame import frame_model
from aope_sim_node.viz.markers import FRAME_ID, ITEM_ID_STRIDE, scene_markers
from aope_sim_node.viz.units import UnitStates
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import read_dataset

pytestmark = pytest.mark.ros

POLICY = "first-valid"
SEED = 3
TOPICS = Topics("")
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_DELETE, _DELETEALL = 2, 3


@pytest.fixture(scope="module")
def viz_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A first-valid LM episode paced at 2000× with the scene at 20 Hz, recorded, with its decision trace (one
    episode: the bag's stamps start again with each episode, so two would interleave; the feed's episode changes
    are tested in test_viz_scene.py)."""
    work = tmp_path_factory.mktemp("viz")
    with ros_environment(work) as env:
        code, output, _ = run_launch(module_command(
            "aope_agents.deploy.launch", "--policy", POLICY, "--seed", str(SEED),
            "--real-time-factor", "2000", "--viz-hz", "20", "--run-id", "0", "--record", str(work / "bag"),
            "--trace", str(work / "traces"), "--run-dir", str(work / "run")), env)
    assert code == 0, output
    return work


def _decoded(bag: Path, topic: str) -> list[tuple[int, object]]:
    """(log time, message) of every message of `topic`, in stamp order, read and decoded by rosbags."""
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        return [(timestamp, reader.deserialize(raw, connection.msgtype)) for connection, timestamp, raw
                in reader.messages(connections=[c for c in reader.connections if c.topic == topic])]


def _headless(seed: int) -> tuple[dict[int, list[dict]], list]:
    """A first-valid episode's snapshots by tick (each one the simulator node hands its feed: after the reset and
    after every step) and its status events."""
    sim = Simulator(load_orders("LM"))
    sim.record_events(True)
    request = sim.reset(seed)
    snapshots: dict[int, list[dict]] = defaultdict(list)
    snapshots[sim.snapshot()["t"]].append(sim.snapshot())
    while hasattr(request, "mask"):
        request = sim.step(int(np.flatnonzero(request.mask)[0]))
        snapshot = sim.snapshot()
        snapshots[snapshot["t"]].append(snapshot)
    return snapshots, sim.drain_events()


def _scene_key(marker: object) -> tuple:
    """What a decoded marker shows, comparable with _spec_key (colours are float32 on the wire)."""
    position, scale, colour = marker.pose.position, marker.scale, marker.color
    return (marker.type, (position.x, position.y, position.z), (scale.x, scale.y, scale.z),
            tuple(np.float32([colour.r, colour.g, colour.b, colour.a])), tuple((p.x, p.y, p.z) for p in marker.points),
            marker.text)


def _spec_key(spec: object) -> tuple:
    return (int(spec.shape), spec.position, spec.scale, tuple(np.float32(spec.colour)), spec.points, spec.text)


def test_recorded_markers_and_statuses_match_the_snapshot_at_their_stamps(viz_run: Path) -> None:
    bag, orders = viz_run / "bag", load_orders("LM")
    arrays, statuses = _decoded(bag, TOPICS.markers), _decoded(bag, TOPICS.status)
    snapshots, events = _headless(SEED)
    shown: dict[tuple[str, int], tuple] = {}
    assert len(arrays) > 20 and arrays[0][1].markers[0].action == _DELETEALL  # an episode's first scene is whole
    for log_time, array in arrays:
        assert {marker.header.frame_id for marker in array.markers} == {FRAME_ID}
        assert {marker.header.stamp.sec * 10**9 + marker.header.stamp.nanosec for marker in array.markers} == {
            log_time}  # stamped with the scene's sim time
        for marker in array.markers:
            if marker.action == _DELETEALL:
                shown.clear()
            elif marker.action == _DELETE:
                del shown[(marker.ns, marker.id)]
            else:
                shown[(marker.ns, marker.id)] = _scene_key(marker)
        tick = log_time // 100_000_000
        candidates = [(snapshot, {key: _spec_key(spec) for key, spec in
                                  scene_markers(frame_model(snapshot, orders, (POLICY,) * 4)).items()})
                      for snapshot in snapshots[tick]]
        matching = [snapshot for snapshot, scene in candidates if scene == shown]
        assert matching, f"the markers at tick {tick} show none of its snapshots"
        snapshot = matching[0]
        for conveyor in range(3):  # and, read off the markers alone, the snapshot's items
            items = sorted(key[1] for key in shown if key[0] == "item" and key[1] // ITEM_ID_STRIDE == conveyor)
            first = snapshot["conveyors"][conveyor]["n_picked"]
            assert [i - conveyor * ITEM_ID_STRIDE for i in items] == list(
                range(first, first + len(snapshot["conveyors"][conveyor]["items"])))
        assert sum(key[0] == "carousel" for key in shown) == sum(slot >= 0 for slot in snapshot["carousel"])
    assert arrays[-1][0] // 100_000_000 == max(snapshots)  # the episode's end is shown
    states = UnitStates().by_tick(events)
    assert [log_time for log_time, _ in statuses] == [tick * 100_000_000 for tick, _ in states]
    for (log_time, array), (tick, expected) in zip(statuses, states, strict=True):
        assert read_statuses(array) == (log_time, expected)


def test_viz_hz_leaves_the_episodes_unchanged(viz_run: Path, tmp_path: Path) -> None:
    assert_same_trace(read_trace(viz_run / "traces" / trace_file_name("LM", SEED, POLICY)),
                      headless_trace(tmp_path, "LM", SEED, POLICY))
    bag = viz_run / "bag"
    recorded = read_episodes(bag)
    assert recorded.lost_messages() == 0 and all(episode.complete for episode in recorded.episodes)
    assert recorded.topic_counts[TOPICS.markers] > 0 and recorded.topic_counts[TOPICS.status] > 0
    with Collector(CollectorConfig(orders="LM")) as collector:  # the training view: the scene is not read
        collector.collect(resolve(POLICY), [SEED], tmp_path / "headless")
    for a, b in zip(read_dataset(bag).episodes, read_dataset(tmp_path / "headless").episodes, strict=True):
        assert a.uid == b.uid and a.t_end == b.t_end
        np.testing.assert_array_equal(a.joint.action, b.joint.action)
        np.testing.assert_array_equal(a.joint.global_state, b.joint.global_state)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _listening(port: int) -> list[str]:
    """The local addresses (hex, as /proc/net shows them) of the TCP sockets listening on `port`, IPv4 and IPv6."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, local_port = fields[1].rsplit(":", 1)
            if int(local_port, 16) == port and fields[3] == "0A":
                found.append(address)
    return found


async def _watch(port: int) -> tuple[list[dict], list[tuple[str, bytes]]]:
    """Connect as the Foxglove app does, subscribe to the advertised markers and status, take messages until the
    whole scene and a status came."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as client:
        channels: list[dict] = []
        while len(channels) < 2:
            message = json.loads(await asyncio.wait_for(client.recv(), 30))
            if message["op"] == "advertise":
                channels += message["channels"]
        by_id = {index: channel["topic"] for index, channel in enumerate(channels)}
        await client.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": index, "channelId": channel["id"]} for index, channel in enumerate(channels)]}))
        received: list[tuple[str, bytes]] = []
        whole = False
        while not (whole and TOPICS.status in {topic for topic, _ in received}):
            frame = await asyncio.wait_for(client.recv(), 30)
            if isinstance(frame, bytes) and frame[0] == 1:  # message data: op, subscription id, log time, payload
                subscription, _ = struct.unpack_from("<IQ", frame, 1)
                received.append((by_id[subscription], frame[13:]))
                whole = whole or (by_id[subscription] == TOPICS.markers and _is_whole_scene(frame[13:]))
        return channels, received


def _is_whole_scene(payload: bytes) -> bool:
    """A MarkerArray that starts with DELETEALL (what a new subscriber gets first)."""
    markers = TYPESTORE.deserialize_cdr(payload, MARKER_ARRAY_TYPE).markers
    return bool(markers) and markers[0].action == _DELETEALL


def test_the_live_server_serves_the_scene_on_127_0_0_1_only(tmp_path: Path) -> None:
    port = _free_port()
    with ros_environment(tmp_path) as env:
        launcher = subprocess.Popen(module_command(
            "aope_agents.deploy.launch", "--policy", POLICY, "--real-time-factor", "200", "--viz-hz", "10",
            "--foxglove", str(port), "--run-dir", str(tmp_path / "run")), env=env, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, cwd=ROOT)
        try:
            deadline = time.monotonic() + 60
            while not _listening(port) and launcher.poll() is None and time.monotonic() < deadline:
                time.sleep(0.1)
            assert _listening(port) == ["0100007F"], "the server must listen on 127.0.0.1 only"
            channels, received = asyncio.run(_watch(port))
        finally:
            launcher.send_signal(signal.SIGINT)
            output = launcher.communicate(timeout=60)[0].decode()
    assert launcher.returncode in (0, 130), output
    assert {(c["topic"], c["encoding"], c["schemaName"], c["schemaEncoding"]) for c in channels} == {
        (TOPICS.markers, "cdr", MARKER_ARRAY_TYPE, "ros2msg"), (TOPICS.status, "cdr", DIAGNOSTIC_ARRAY_TYPE,
                                                                 "ros2msg")}
    scenes = [TYPESTORE.deserialize_cdr(payload, MARKER_ARRAY_TYPE) for topic, payload in received
              if topic == TOPICS.markers]
    # a new subscriber gets the whole scene: the belts, the robots, the boxes' labels and the sim time
    whole = next(scene for scene in scenes if scene.markers[0].action == _DELETEALL)
    assert {marker.ns for marker in whole.markers[1:]} >= {"static", "robot", "box_label", "info"}
    assert {marker.header.frame_id for marker in whole.markers} == {FRAME_ID}
    status = next(payload for topic, payload in received if topic == TOPICS.status)
    assert len(read_statuses(TYPESTORE.deserialize_cdr(status, DIAGNOSTIC_ARRAY_TYPE))[1]) == 9


@pytest.mark.parametrize(("options", "message"), [
    (["--viz-hz", "10"], "launch: --viz-hz needs --real-time-factor > 0"),
    (["--real-time-factor", "10", "--foxglove", "8765"], "launch: --foxglove needs --viz-hz HZ"),
])
def test_viz_options_are_checked_before_anything_starts(tmp_path: Path, options: list[str], message: str) -> None:
    done = subprocess.run(module_command("aope_agents.deploy.launch", *options, "--run-dir", str(tmp_path / "run")),
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.startswith(message), done.stderr
    assert not (tmp_path / "run").exists()

"""The scene the simulator node publishes, without ROS nodes (aope_sim_node.viz): markers built from real snapshots
keep their ids from scene to scene, a diff holds only what changed and DELETE for what left, every unit's status
follows the status events, and the feed starts each episode with a whole scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from aope_interfaces_py.diagnostics import Level, read_statuses
from aope_interfaces_py.topics import Topics
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.viz.feed import VizFeed
from aope_sim_node.viz.frame import frame_model
from aope_sim_node.viz.markers import ITEM_ID_STRIDE, FRAME_ID, scene_diff, scene_markers
from aope_sim_node.viz.units import UNITS, UnitStates, unit_name

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("first-valid",) * 4
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _first_valid_states(seed: int, decisions: int | None = None) -> list[tuple[dict, list]]:
    """(snapshot, status events since the one before) after the reset and after each step of a first-valid LM
    episode, as the simulator node captures them."""
    sim = Simulator(load_orders("LM"))
    sim.record_events(True)
    request = sim.reset(seed)
    states = [(sim.snapshot(), sim.drain_events())]
    while hasattr(request, "mask") and (decisions is None or len(states) <= decisions):
        request = sim.step(int(np.flatnonzero(request.mask)[0]))
        states.append((sim.snapshot(), sim.drain_events()))
    return states


@pytest.fixture(scope="module")
def episode() -> list[tuple[dict, list]]:
    return _first_valid_states(1)


def test_a_diff_holds_the_changed_markers_and_deletes_what_left_with_stable_ids(episode: list) -> None:
    orders = load_orders("LM")
    scenes = [scene_markers(frame_model(snapshot, orders, POLICIES)) for snapshot, _ in episode]
    picks = 0
    for before, after, (snapshot_before, _), (snapshot_after, _) in zip(scenes, scenes[1:], episode, episode[1:]):
        diff = scene_diff(before, after)
        applied = {key: marker for key, marker in before.items() if key not in diff.deleted}
        applied.update((marker.key, marker) for marker in diff.changed)
        assert applied == after  # the diff turns one scene into the next
        assert all(before.get(marker.key) != marker for marker in diff.changed)  # nothing unchanged is sent
        assert not any(key[0] == "static" for key in (*diff.deleted, *(m.key for m in diff.changed)))
        for conveyor in range(3):
            old = snapshot_before["conveyors"][conveyor]
            new = snapshot_after["conveyors"][conveyor]
            left = new["n_picked"] - old["n_picked"]
            first = conveyor * ITEM_ID_STRIDE + old["n_picked"]
            # the items picked meanwhile are deleted by their ids; those still there keep theirs and never go back
            assert {("item", first + i) for i in range(left)} <= set(diff.deleted)
            kept = old["items"][left:]
            for i, (x, kind) in enumerate(kept):
                key = ("item", first + left + i)
                assert key in after and new["items"][i][1] == kind and new["items"][i][0] >= x
            picks += left
    assert picks == sum(conveyor["n_picked"] for conveyor in episode[-1][0]["conveyors"]) > 100
    carousel_deletes = sum(key[0] == "carousel" for a, b in zip(scenes, scenes[1:]) for key in scene_diff(a, b).deleted)
    assert carousel_deletes > 100  # the items PR2 took from the carousel


def test_each_tick_of_status_events_gives_every_units_status(episode: list) -> None:
    events = [event for _, captured in episode for event in captured]
    by_tick = UnitStates().by_tick(events)
    assert [tick for tick, _ in by_tick] == sorted({event[0] for event in events})
    last: dict = {}
    for tick, statuses in by_tick:
        for event in (e for e in events if e[0] == tick):
            last[(event[1], event[2])] = event
        assert [status.name for status in statuses] == [unit_name(unit) for unit in UNITS]
        for unit, status in zip(UNITS, statuses):
            if unit in last:
                _, _, _, name, reason = last[unit]
                assert (status.values["status"], status.values["reason"]) == (name, reason)
                assert status.level is (Level.WARN if name in ("waiting", "blocked") else Level.OK)
            else:
                assert status.message == "idle (not started)"


def test_the_feed_starts_each_episode_with_a_whole_scene_and_holds_back_what_the_clock_has_not_reached() -> None:
    topics = Topics("")
    feed = VizFeed(topics, load_orders("LM"))
    first, second = _first_valid_states(1, decisions=40), _first_valid_states(2, decisions=40)
    for index, (snapshot, events) in enumerate(first):
        feed.capture(snapshot, events, POLICIES, new_episode=index == 0)
    ahead = first[-1][0]["t"]
    assert all(TYPESTORE.deserialize_cdr(payload, "diagnostic_msgs/msg/DiagnosticArray").header.stamp.sec * 10
               < ahead for topic, payload in feed.due(ahead - 1) if topic == topics.status)
    for index, (snapshot, events) in enumerate(second):
        feed.capture(snapshot, events, POLICIES, new_episode=index == 0)
    messages = feed.due(None)
    markers = [TYPESTORE.deserialize_cdr(payload, "visualization_msgs/msg/MarkerArray")
               for topic, payload in messages if topic == topics.markers]
    assert len(markers) == 2  # the first episode's last scene, then the second one's
    scene_one, scene_two = markers
    assert scene_two.markers[0].action == 3  # DELETEALL: a whole scene follows
    assert {m.header.frame_id for array in markers for m in array.markers} == {FRAME_ID}
    assert {(m.ns, m.id) for m in scene_two.markers[1:]} == set(
        scene_markers(frame_model(second[-1][0], load_orders("LM"), POLICIES)))
    assert scene_two.markers[1].header.stamp.sec * 10 + scene_two.markers[1].header.stamp.nanosec // 100_000_000 \
        == second[-1][0]["t"]
    stamps = [read_statuses(TYPESTORE.deserialize_cdr(payload, "diagnostic_msgs/msg/DiagnosticArray"))[0]
              for topic, payload in messages if topic == topics.status]
    assert stamps and stamps[-1] // 100_000_000 <= second[-1][0]["t"]


def test_the_foxglove_layout_shows_the_markers_and_each_units_status() -> None:
    layout = json.loads((ROOT / "aope_sim_node" / "viz" / "foxglove_layout.json").read_text())
    topics = Topics("")
    panels = layout["configById"]
    three_d = next(config for name, config in panels.items() if name.startswith("3D!"))
    assert three_d["followTf"] == FRAME_ID and topics.markers in three_d["topics"]
    states = next(config for name, config in panels.items() if name.startswith("StateTransitions!"))
    assert [path["value"] for path in states["paths"]] == [
        f'{topics.status}.status[:]{{name=="{unit_name(unit)}"}}.message' for unit in UNITS]
    assert set(panels) <= {layout["layout"]["first"], layout["layout"]["second"]}

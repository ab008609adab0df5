"""Under launch.sh --fallback in a paced run, sim time keeps its pace while an answer is late (issue 20 item 1): a PR1
agent stopped (SIGSTOP, by its PID) for a known wall time costs sim time, PR1 waits for its controller meanwhile
(status waiting/"controller" in the recorded sim/status, decoded with rosbags) while the other units work on, and
its decision is applied that much later (decision_applied.applied_frame says when). Without --fallback the episodes
stay exact (test_fallback_ros.py, test_bag_ros.py, test_viz.py compare them with headless runs)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from ros_support import launch_with_a_stopped_node, ros_environment
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.diagnostics import read_statuses
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_episodes import read_episodes

pytestmark = [pytest.mark.ros, pytest.mark.slow]

T_END_ANSWERED_AT_ONCE = 51189  # LM seed 1, first-valid (AOPE_SPEC.md §12), as headless and lockstep give it
RTF = 1000
STOP_S = 1.5


def _pr1_statuses(bag: Path) -> list[tuple[int, str, str, set[str]]]:
    """(tick, PR1's status, reason, the other units' statuses) of every recorded sim/status message."""
    topic = Topics("").status
    out = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for connection, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic == topic]):
            stamp_ns, statuses = read_statuses(reader.deserialize(raw, connection.msgtype))
            pr1 = [s for s in statuses if s.hardware_id == "PR1/0"][0]
            others = {f"{s.hardware_id} {s.values['status']}" for s in statuses if s.hardware_id != "PR1/0"}
            out.append((stamp_ns // 100_000_000, pr1.values["status"], pr1.values["reason"], others))
    return out


def test_a_stopped_agent_costs_sim_time_and_its_unit_waits(tmp_path: Path) -> None:
    run_dir, bag, summary = tmp_path / "run", tmp_path / "bag", tmp_path / "summary.json"
    with ros_environment(tmp_path) as env:
        # a deadline longer than the stop: PR1's own answer, late, is applied (no fallback decision)
        code, output = launch_with_a_stopped_node(
            ["--orders", "LM", "--seed", "1", "--policy", "first-valid", "--fallback", "best",
             "--decision-deadline-ms", "20000", "--agent-lost-timeout-s", "60", "--answer-timeout-s", "30",
             "--real-time-factor", str(RTF), "--viz-hz", "20", "--record", str(bag), "--summary", str(summary)],
            env, run_dir, "aope-pr1", after_s=1.0, stop_s=STOP_S)
    assert code == 0, output
    assert json.loads(summary.read_text())["ros"]["fallbacks"] == {}
    [record] = read_episodes(bag).episodes
    assert record.complete and record.end is not None, record.problems
    stopped_ticks = STOP_S * RTF * 10
    # the world ran on while PR1's answer was late: the makespan grew by most of the stop (PR1 is the bottleneck)
    assert record.end.t_end > T_END_ANSWERED_AT_ONCE + 0.6 * stopped_ticks, record.end.t_end
    # PR1 waited for its controller over that stretch, while the other units changed status
    statuses = _pr1_statuses(bag)
    longest = (0, 0)  # the longest run of messages showing PR1 waiting for its controller: [first, end)
    first = None
    for i, (_, status, reason, _) in enumerate([*statuses, (0, "", "", set())]):
        if (status, reason) == ("waiting", "controller"):
            first = i if first is None else first
        elif first is not None:
            longest, first = max(longest, (first, i), key=lambda run: statuses[min(run[1], len(statuses) - 1)][0]
                                 - statuses[run[0]][0]), None
    first, end = longest
    assert end > first, "PR1 never shown waiting for its controller"
    waited_from, applied_at = statuses[first][0], statuses[end][0]
    assert applied_at - waited_from > 0.6 * stopped_ticks, (waited_from, applied_at)
    assert len({frozenset(others) for _, _, _, others in statuses[first:end]}) > 1  # the others worked on
    # its decision requested then was applied that much later: PR1's next request comes only after the stretch,
    # other agents' decisions were requested in between
    applied = record.applied
    assert applied is not None
    pr1_frames = sorted(int(f) for f, a in zip(applied.frame, applied.agent) if a == AgentId.PR1)
    asked = max(f for f in pr1_frames if f <= waited_from)
    following = min(f for f in pr1_frames if f > asked)
    assert following >= applied_at > asked + 0.6 * stopped_ticks
    # the tick it was applied at is on the wire: later than its request tick by the sim time PR1 waited, where the
    # statuses show the wait end
    [held] = [int(t) for f, t, a in zip(applied.frame, applied.applied_frame, applied.agent)
              if a == AgentId.PR1 and f == asked]
    assert statuses[end - 1][0] <= held <= applied_at, (statuses[end - 1][0], held, applied_at)
    assert held - asked > 0.6 * stopped_ticks
    between = [int(f) for f, a in zip(applied.frame, applied.agent) if a != AgentId.PR1 and asked < f < applied_at]
    assert between, ("no other decision while PR1 waited", asked, held, applied_at,
                     sorted(int(f) for f, a in zip(applied.frame, applied.agent) if a != AgentId.PR1))

"""scripts/fault_study.sh over real processes (issue 20 item 5): a tiny run — two LM episodes, one SIGKILL and one
stall per episode, a high real-time factor — whose JSON is checked against its bags read independently (rosbags)
and against headless evaluate.sh."""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from ros_support import ROOT, ros_environment
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES
from aope_interfaces_py.topics import Topics
from aope_sim_node.sim.orders import load_orders
from aope_trainer.evaluation.evaluate import evaluate
from aope_trainer.evaluation.fault_study import parse_faults

pytestmark = [pytest.mark.ros, pytest.mark.slow]

_APPLIED_HEAD = codec.head_columns(codec.DecisionAppliedMsg)


def _applied(bag: Path) -> list[tuple[int, int, int, int, str, int]]:
    """(episode, agent, k, frame, fallback, applied_frame) of every decision_applied message, read by rosbags."""
    rows = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == Topics("").applied]
        for connection, _, raw in reader.messages(connections=connections):
            message = reader.deserialize(raw, connection.msgtype)
            data = message.data
            layout = {dim.label: dim.size for dim in message.layout.dim}
            fallback = next(label.split("=", 1)[1] for label in layout if label.startswith("fallback="))
            rows.append((int(data[_APPLIED_HEAD["episode"]]), int(data[_APPLIED_HEAD["agent"]]),
                         int(data[_APPLIED_HEAD["k"]]), int(data[_APPLIED_HEAD["frame"]]), fallback,
                         int(data[_APPLIED_HEAD["applied_frame"]])))
    return rows


# a deadline well above a loaded machine's round trip (a control episode's PC answer once took over 200 ms in a CI
# run beside a training), and a stall well above the deadline
REAL_TIME_FACTOR = 1000
DEADLINE_S = 0.5
FAULTS = "kill:1,stall:1500"


def test_a_tiny_fault_study_reports_what_its_bags_hold(tmp_path: Path) -> None:
    out, png = tmp_path / "faults.json", tmp_path / "faults.png"
    with ros_environment(tmp_path) as env:
        done = subprocess.run(
            ["bash", str(ROOT / "scripts" / "fault_study.sh"), "--orders", "LM", "--policy", "first-valid",
             "--episodes", "2", "--seed", "1", "--faults", FAULTS, "--real-time-factor", str(REAL_TIME_FACTOR),
             "--decision-deadline-ms", str(DEADLINE_S * 1000),
             "--run-dir", str(tmp_path / "runs"), "--json", str(out), "--png", str(png)],
            env=env, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(out.read_text())
    assert png.stat().st_size > 0
    headless = [end.makespan_s for end in evaluate(load_orders("LM"), "first-valid", [1, 2], jobs=1, progress=False)]
    assert result["headless"]["makespans_s"] == headless
    # no fault, no fallback; under --fallback a paced episode's sim time runs on during every round trip, so the
    # control shows what pacing alone costs against the lockstep (headless) episodes
    assert sum(result["control"]["fallbacks"].values()) == 0 and len(result["control"]["makespans_s"]) == 2
    assert result["control"]["change_pct"] == pytest.approx(
        100 * (np.mean(result["control"]["makespans_s"]) / np.mean(headless) - 1))
    faults = result["faults"]
    assert len(faults) <= 2 * len(parse_faults(FAULTS))
    kills = [fault for fault in faults if fault["kind"] == "kill"]
    assert kills and result["faulted"]["restarts"] == len(kills)
    for name in ("control", "faulted"):
        report = result[name]
        assert report["episodes_completed"] == 2 and report["lost_messages"] == 0, report
        rows = _applied(Path(report["bag"]))
        # the fallbacks per agent, counted in the bag by another reader
        counted = Counter(AGENT_NAMES[agent] for _, agent, _, _, reason, _ in rows if reason != codec.FALLBACK_NONE)
        assert report["fallbacks"] == {name: counted.get(name, 0) for name in AGENT_NAMES}, (report, counted)
        assert len(rows) == len({(episode, k) for episode, _, k, _, _, _ in rows})  # each decision applied once
    rows = _applied(Path(result["faulted"]["bag"]))
    for fault in faults:
        agent = AGENT_NAMES.index(fault["agent"])
        later = sorted((k, frame, reason, applied) for episode, a, k, frame, reason, applied in rows
                       if episode == fault["episode"] and a == agent and frame > round(fault["sim_s"] * 10))
        if not later:
            continue
        assert (fault["request_tick"], fault["applied_tick"]) == later[0][1:4:2], fault
        assert fault["sim_wait_s"] == pytest.approx((later[0][3] - later[0][1]) / 10), fault
        held = next((i for i, (_, _, reason, _) in enumerate(later) if reason == codec.FALLBACK_NONE), len(later))
        assert fault["fallback_decisions"] == held, (fault, later[:held + 1])
        if later[0][2] == "deadline":  # the study's wall time of that decision: at least the deadline it missed,
            assert fault["wall_wait_s"] >= DEADLINE_S * 0.95, fault
            # and sim time ran on meanwhile at its pace
            assert fault["sim_wait_s"] >= DEADLINE_S * 0.95 * REAL_TIME_FACTOR, fault
    faulted = result["faulted"]
    assert np.isclose(faulted["mean_s"], np.mean(faulted["makespans_s"])) and "p_value" in faulted

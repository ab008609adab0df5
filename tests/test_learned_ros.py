"""A learned policy over ROS: launch.sh with `ckpt:` (five real processes, each agent node loading its actor), or
with `onnx:` files exported from it, gives the headless trace of the same spec and seeds, and its summary names
the resolved ids and their files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from learned_support import make_checkpoint
from ros_support import assert_same_trace, headless_trace, module_command, ros_environment, run_launch

from aope_agents.learned.checkpoint import read_checkpoint
from aope_agents.learned.onnx_file import export_onnx
from aope_agents.policies.registry import resolve
from aope_sim_node.episode.tracing import trace_file_name
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.traces import read_trace

pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.mark.parametrize("kind", ["ckpt", "onnx"])
def test_learned_policy_over_ros_gives_the_headless_trace(kind: str, tmp_path: Path) -> None:
    lm = load_orders("LM")
    checkpoint = tmp_path / "ckpt"
    make_checkpoint(checkpoint, lm, seed=12, output_gain=1.0)
    if kind == "onnx":
        export_onnx(read_checkpoint(checkpoint), tmp_path / "onnx")
    spec = f"{kind}:{tmp_path / kind}"
    joint = resolve(spec, lm)
    traces, summary = tmp_path / "traces", tmp_path / "summary.json"
    with ros_environment(tmp_path) as env:
        code, output, _ = run_launch(
            module_command("aope_agents.deploy.launch", "--orders", "LM", "--seed", "5", "--episodes", "2",
                           "--policy", spec, "--trace", str(traces), "--summary", str(summary),
                           "--run-dir", str(tmp_path / "run")), env, timeout_s=180.0)
    assert code == 0, output
    for seed in (5, 6):
        assert_same_trace(read_trace(traces / trace_file_name("LM", seed, joint.name)),
                          headless_trace(tmp_path, "LM", seed, spec))
    data = json.loads(summary.read_text())
    assert data["policy"] == joint.name and data["policies"] == joint.provenance

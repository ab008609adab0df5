"""launch.sh --fallback and --swap-at end to end (issue 20 items 1 and 4): real processes on an isolated domain.

A PC agent stopped (SIGSTOP, by its PID) for 3 s and continued: its decisions meanwhile are the simulator's
fallback's, first for the deadline and then, once it is lost, at once; its late answers are refused as stale and
counted; then it answers again, and the recorded bag holds every decision once, the fallbacks flagged. A PC whose
answer is rejected has that decision answered by the fallback. A launch with scheduled swaps gives the episodes of
evaluate.sh with the same swaps, and inspect_bag.sh shows who answered which ticks."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from ros_support import ROOT, launch_with_a_stopped_node, module_command, ros_environment, run_launch
from test_ros_robustness import _result, run_with_hand_made_pc

from aope_interfaces_py import codec
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.sim.contract import episode_json
from aope_sim_node.sim.orders import load_orders
from aope_trainer.data.dataset import FallbackDecisionError, read_dataset
from aope_trainer.evaluation.evaluate import evaluate

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _inspect(bag: Path, tmp_path: Path) -> tuple[str, dict[str, object]]:
    report = tmp_path / "inspect.json"
    done = subprocess.run(["bash", str(ROOT / "scripts" / "inspect_bag.sh"), str(bag), "--json", str(report)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout, json.loads(report.read_text())


def test_a_stalled_agent_is_answered_by_the_fallback_and_takes_over_again(tmp_path: Path) -> None:
    run_dir, bag, summary = tmp_path / "run", tmp_path / "bag", tmp_path / "summary.json"
    with ros_environment(tmp_path) as env:
        # paced: the LM episode takes ~8.5 s of wall time, so that PC stops in its middle and answers after
        code, output = launch_with_a_stopped_node(
            ["--orders", "LM", "--seed", "1", "--policy", "first-valid", "--fallback", "best",
             "--agent-lost-timeout-s", "0.6", "--answer-timeout-s", "0.5", "--real-time-factor", "600",
             "--record", str(bag), "--summary", str(summary)], env, run_dir, "aope-pc", after_s=0.8, stop_s=3.0)
    assert code == 0, output
    data = json.loads(summary.read_text())
    fallbacks = data["ros"]["fallbacks"]
    assert set(fallbacks) == {"PC.deadline", "PC.lost"} and fallbacks["PC.deadline"] >= 1, fallbacks
    assert data["fallback"]["policies"] == {"FR": "F3", "PC": "P7", "PR1": "R4", "PR2": "S2"}  # LM's best rules
    assert data["ros"]["rejected"]["stale"] >= 1, data["ros"]  # its answers after the stall, refused and counted
    assert "fallbacks PC.deadline" in output and "rejected" in output
    # the bag: every decision once (complete), the fallbacks flagged, PC's own policy before and after them
    episodes = read_episodes(bag)
    [record] = episodes.episodes
    assert record.complete and episodes.lost_messages() == 0, record.problems
    assert record.end is not None and record.end.fallbacks == fallbacks
    pc_runs = record.policy_ranges()["PC"]
    assert (pc_runs[0]["policy"], pc_runs[0]["fallback"]) == ("first-valid", "none")
    assert (pc_runs[-1]["policy"], pc_runs[-1]["fallback"]) == ("first-valid", "none")
    flagged = [run for run in pc_runs if run["fallback"] != codec.FALLBACK_NONE]
    assert {run["policy"] for run in flagged} == {"P7"} and {run["fallback"] for run in flagged} == {"deadline", "lost"}
    assert sum(run["decisions"] for run in flagged) == sum(fallbacks.values())
    applied = record.applied
    assert applied is not None and (applied.log_prob[applied.fallback != "none"] == 0).all()
    # paced: sim time ran on while each deadline fallback waited for its deadline (0.2 s wall, 120 s sim at 600x)
    waited = (applied.applied_frame - applied.frame)[applied.fallback == "deadline"]
    assert (waited >= 0.95 * 0.2 * 600 * 10).all(), waited
    text, report = _inspect(bag, tmp_path)
    assert "fallback P7 (deadline) ticks" in text and "fallback P7 (lost) ticks" in text, text
    assert report["episodes"][0]["fallbacks"] == fallbacks  # type: ignore[index]
    with pytest.raises(FallbackDecisionError, match=r"decisions were answered by the simulator's fallback policy.*"
                                                    r"episode 0 seed 1 PC k \d+ tick \d+ \(deadline\)"):
        read_dataset(bag)


def test_a_rejected_answer_is_answered_by_the_fallback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the hand-made PC sends bad answers for its first decision with a masked action, then none
    deployment, sim, pc = run_with_hand_made_pc(tmp_path, monkeypatch, fallback="F3,P7,R4,S2",
                                                decision_deadline_ms=5000.0, answer_timeout_s=10.0,
                                                agent_lost_timeout_s=10.0)
    sim_log = (deployment.run_dir / "sim.log").read_text()
    assert sim.returncode == 0, sim_log
    result = _result(deployment)
    # the out-of-range answer is refused and the fallback answers at once (no deadline, no re-send: both 5-10 s
    # away); the masked one that follows is then too late; undecodable answers name no decision
    assert result["fallbacks"] == {"PC.rejected": 1}, sim_log
    assert result["rejected"] == {"malformed": 1, "unknown": 1, "stale": 1, "out_of_range": 1, "masked": 0,
                                  "nan": 1}, sim_log
    assert result["resent"] == 0 and pc.attempts_seen == []
    assert f"decision {pc.target_k} (tick" in sim_log and "answered by the fallback P7 (rejected)" in sim_log


def test_scheduled_swaps_give_the_headless_episodes(tmp_path: Path) -> None:
    swaps = "1000:pc=random;2000:pr1=R0;2500:pc=P2"
    bag, summary = tmp_path / "bag", tmp_path / "summary.json"
    with ros_environment(tmp_path) as env:
        code, output, _ = run_launch(
            module_command("aope_agents.deploy.launch", "--orders", "LM", "--seed", "3", "--episodes", "2",
                           "--policy", "F3-P7-R4-S2", "--swap-at", swaps, "--record", str(bag), "--summary",
                           str(summary), "--run-dir", str(tmp_path / "run")), env)
    assert code == 0, output
    headless = evaluate(load_orders("LM"), "F3-P7-R4-S2", [3, 4], jobs=1, progress=False, swap_at=swaps)
    unswapped = evaluate(load_orders("LM"), "F3-P7-R4-S2", [3, 4], jobs=1, progress=False)
    data = json.loads(summary.read_text())
    assert data["episodes"] == [episode_json(end) for end in headless] != [episode_json(end) for end in unswapped]
    assert data["swap_at"] == swaps
    for record in read_episodes(bag).episodes:  # lockstep: every decision applied at its request's tick
        assert record.applied is not None and (record.applied.applied_frame == record.applied.frame).all()
    text, report = _inspect(bag, tmp_path)
    for episode in report["episodes"]:  # type: ignore[attr-defined]
        ranges = episode["policy_ranges"]
        assert [run["policy"] for run in ranges["PC"]] == ["P7", "random:0", "P2"]  # every episode starts with P7
        assert ranges["PC"][0]["last_tick"] < 10000 <= ranges["PC"][1]["first_tick"]
        assert ranges["PC"][1]["last_tick"] < 25000 <= ranges["PC"][2]["first_tick"]
        assert [run["policy"] for run in ranges["PR1"]] == ["R4", "R0"] and ranges["PR1"][1]["first_tick"] >= 20000
        assert [run["policy"] for run in ranges["FR"]] == ["F3"] and episode["policies"]["PR2"] == ["S2"]
    assert "PC: P7 ticks 4-" in text and ", random:0 ticks " in text

"""The standalone recorder (scripts/record.sh) against real deployments: started before a lockstep launch it
records the whole run (the simulator waits for it), and a recorder that falls behind — suspended with SIGSTOP
while the deployment runs on — reports what it lost in its report, its exit code and inspect_bag alike (the issue:
89 messages kept, both episodes incomplete, "0 lost" and exit 0); the wait for a recorder is bounded. A
launch.sh --record bag cut anywhere keeps every episode that ended before the cut."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from ros_support import ros_environment, wait_for

from aope_interfaces_py.domain import announce_recorder
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.inspect_bag import main as inspect_main
from aope_sim_node.recording.replay_data import orders_from_bag
from tests.test_bag_damage import assert_salvage_loses_only_the_episode_in_flight

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
CUTS = [i / 16 for i in range(1, 16)]


@contextmanager
def _recording(out: Path, env: dict[str, str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    """record.sh into `out`, running once its bag file exists (its node, and so its ready publisher, are up);
    stopped with SIGINT when the block ends, unless the block stopped it."""
    with log.open("wb") as stream:
        recorder = subprocess.Popen([str(SCRIPTS / "record.sh"), str(out)], env=env, stdout=stream,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        try:
            wait_for(lambda: (out / f"{out.name}_0.mcap").exists() or recorder.poll() is not None, 60,
                     "the recorder's bag file")
            assert recorder.poll() is None, log.read_text()
            yield recorder
            recorder.send_signal(signal.SIGINT)
            recorder.wait(timeout=60)
        finally:
            if recorder.poll() is None:
                os.killpg(recorder.pid, signal.SIGKILL)
                recorder.wait()


def _launch(tmp_path: Path, env: dict[str, str], *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([str(SCRIPTS / "launch.sh"), "--run-dir", str(tmp_path / "run"), *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_a_recorder_started_before_a_lockstep_launch_records_the_whole_run(tmp_path: Path) -> None:
    out = tmp_path / "bag"
    with ros_environment(tmp_path) as env, _recording(out, env, tmp_path / "recorder.log") as recorder:
        with _launch(tmp_path, env, "--episodes", "3") as launch:
            output = launch.communicate(timeout=180)[0]
        assert launch.returncode == 0, output
    log = (tmp_path / "recorder.log").read_text()
    assert recorder.returncode == 0, log
    assert "0 lost" in log and "incomplete" not in log, log
    sim_log = (tmp_path / "run" / "sim.log").read_text()
    assert -1 < sim_log.find(f"(pid {recorder.pid}) ready") < sim_log.find("episode 0: seed 1"), sim_log
    bag = read_episodes(out)
    assert [record.seed for record in bag.episodes] == [1, 2, 3]
    assert all(record.complete for record in bag.episodes), [record.problems for record in bag.episodes]
    assert bag.recorder_reports() == [{"lost_messages": "0", "episodes_checked": "3", "episodes_unfinished": "0"}]
    assert inspect_main([str(out)]) == 0
    assert_salvage_loses_only_the_episode_in_flight(out, tmp_path, CUTS)


def test_a_recorder_that_falls_behind_reports_what_it_lost(tmp_path: Path) -> None:
    """SIGSTOP while the lockstep deployment runs on: more messages than a writer keeps (STREAM_DEPTH) go by, so
    the recorder cannot get them all; the simulator's counts, the agents' answers included, tell."""
    out = tmp_path / "bag"
    episodes = 12
    with ros_environment(tmp_path) as env, _recording(out, env, tmp_path / "recorder.log") as recorder:
        lines = []
        with _launch(tmp_path, env, "--episodes", str(episodes)) as launch:
            assert launch.stdout is not None
            for line in launch.stdout:
                lines.append(line)
                if line.startswith("episode 1/"):
                    os.killpg(recorder.pid, signal.SIGSTOP)
                if line.startswith("episode 8/"):
                    os.killpg(recorder.pid, signal.SIGCONT)
            launch.wait(timeout=180)
        os.killpg(recorder.pid, signal.SIGCONT)
        assert launch.returncode == 0, "".join(lines)
    log = (tmp_path / "recorder.log").read_text()
    assert recorder.returncode == 1, log
    bag = read_episodes(out)
    [report] = bag.recorder_reports()
    lost = int(report["lost_messages"])
    assert lost > 0 and " 0 lost" not in log, log
    assert any(key.startswith("lost.") and key.endswith("/action") for key in report), report
    incomplete = [record for record in bag.episodes if not record.complete]
    assert incomplete and bag.lost_messages() > 0
    assert inspect_main([str(out)]) == 1


def test_a_launch_record_bag_cut_anywhere_keeps_every_episode_before_the_cut(tmp_path: Path) -> None:
    """The issue's case: a bag of several episodes cut at half its size salvaged one complete episode of about three
    recorded before the cut (an episode's start and end lay in other chunks than its decisions)."""
    out = tmp_path / "bag"
    with ros_environment(tmp_path) as env:
        finished = subprocess.run([str(SCRIPTS / "launch.sh"), "--episodes", "4", "--record", str(out),
                                   "--run-dir", str(tmp_path / "run")], env=env, capture_output=True, text=True,
                                  timeout=180)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    kept = assert_salvage_loses_only_the_episode_in_flight(out, tmp_path, CUTS)
    assert kept[len(CUTS) // 2] >= 1 and kept[-1] >= 3, kept


def test_the_simulator_waits_for_an_announced_recorder_only_so_long(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A process announced as a recorder that never says it is ready (this test) holds the first episode back for
    recorder_timeout_s, then the simulator starts with a warning naming it."""
    with ros_environment(tmp_path) as env:
        monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
        with announce_recorder(Topics("").recorder_ready):
            finished = subprocess.run([str(SCRIPTS / "launch.sh"), "--episodes", "1", "--run-dir",
                                       str(tmp_path / "run")], env=env, capture_output=True, text=True, timeout=180)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    sim_log = (tmp_path / "run" / "sim.log").read_text()
    waiting = f"waiting up to 10.0 s for 1 recorder(s) (pid {os.getpid()}) running already"
    gave_up = f"1 recorder(s) (pid {os.getpid()}) did not announce within 10.0 s: starting without them"
    assert -1 < sim_log.find(waiting) < sim_log.find(gave_up) < sim_log.find("episode 0: seed 1"), sim_log


@pytest.mark.parametrize("recorder", ["composed", "standalone"])
def test_a_bag_embeds_the_t_ofs_the_simulator_ran_with(recorder: str, tmp_path: Path) -> None:
    """Replay data carries the launch's --t-ofs, not the order set's own (the recorder took no t_ofs before)."""
    out = tmp_path / "bag"
    standalone = ["--recorder", "standalone"] if recorder == "standalone" else []
    with ros_environment(tmp_path) as env:
        finished = subprocess.run([str(SCRIPTS / "launch.sh"), "--episodes", "1", "--t-ofs", "7.25", "--record",
                                   str(out), *standalone, "--run-dir", str(tmp_path / "run")], env=env,
                                  capture_output=True, text=True, timeout=180)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    [file] = read_episodes(out).files
    assert orders_from_bag(file).t_ofs == 7.25

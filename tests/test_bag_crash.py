"""A crash never loses a finished episode (issue 16 item 1): the writing process killed with SIGKILL at any moment
leaves a bag whose salvage keeps every episode whose end was printed, complete, and that can be re-simulated from
what the bag embeds (its order data, each episode's seed and applied actions).

The simulator of `launch.sh --record` (the recorder in its process) is killed before any episode ended, right
after a printed end at full speed, and in the middle of a paced episode some time after one (the issue's case: a
0-byte file); the standalone recorder (record.sh) right after it logged an episode as in its bag file."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from ros_support import (ROOT, launched_nodes, mapped_ports, module_command, own_segments, remove_shm_left_by,
                         ros_environment, wait_for)

from aope_sim_node.recording.bag_episodes import BagEpisodes, read_episodes
from aope_sim_node.recording.inspect_bag import main as inspect_main
from aope_sim_node.sim.orders import load_orders
from aope_trainer.render.replay import replay_inputs, simulate_recorded

pytestmark = pytest.mark.ros

_LOGGED = re.compile(r"episode (\d+) seed (\d+) \(run (\d+)\): in the bag file")
PACED = "2500"
"""real-time factor of the paced runs: a first-valid LM episode takes about 2 s"""


def _launch(tmp_path: Path, env: dict[str, str], *options: str) -> subprocess.Popen[str]:
    return subprocess.Popen(module_command("aope_agents.deploy.launch", "--policy", "first-valid", "--run-dir",
                                           str(tmp_path / "run"), "--grace-s", "5", *options),
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)


def _node(launcher: subprocess.Popen[str], name: str) -> int:
    pids: list[int] = []

    def found() -> bool:
        pids[:] = [pid for pid in launched_nodes(launcher.pid)
                   if Path(f"/proc/{pid}/comm").read_text().strip() == name]
        return bool(pids)

    wait_for(found, 60, f"the launcher's {name} process")
    return pids[0]


def _read_until(launcher: subprocess.Popen[str], prefix: str) -> list[str]:
    """The launcher's output up to its first line starting with `prefix`."""
    assert launcher.stdout is not None
    lines = []
    for line in launcher.stdout:
        lines.append(line)
        if line.startswith(prefix):
            return lines
    raise AssertionError(f"no line {prefix!r} in the launch's output:\n{''.join(lines)}")


def _printed(run_dir: Path) -> list[tuple[int, int, int]]:
    """The uids of the episodes whose result the simulator wrote (what launch prints)."""
    results = run_dir / "results.jsonl"
    lines = results.read_text().splitlines() if results.exists() else []
    return [(row["run"], row["episode"], row["seed"]) for row in map(json.loads, lines)]


def assert_resimulates(out: Path, bag: BagEpisodes) -> None:
    """Every complete episode replays from the order data and seed the bag embeds and its applied actions, with the
    renderer's re-simulation (render.replay): the same request and critic state at every k, the same end."""
    orders, episodes = replay_inputs(out, salvage=True)
    assert orders.sha256 == load_orders("LM").sha256
    assert [episode.seed for episode in episodes] == [record.seed for record in bag.episodes if record.complete]
    for episode in episodes:
        simulate_recorded(orders, episode)  # ReplayMismatchError names the first decision that differs


def assert_salvage_keeps(out: Path, printed: list[tuple[int, int, int]], tmp_path: Path) -> BagEpisodes:
    """The salvaged bag holds every printed episode complete, and inspect_bag.sh --salvage says so."""
    bag = read_episodes(out, salvage=True)
    complete = [record.uid for record in bag.episodes if record.complete]
    assert set(printed) <= set(complete), (printed, [(r.uid, r.problems) for r in bag.episodes], bag.damage)
    report = tmp_path / "inspect.json"
    inspect_main([str(out), "--salvage", "--json", str(report)])
    kept = {(e["run"], e["episode"], e["seed"]) for e in json.loads(report.read_text())["episodes"] if e["complete"]}
    assert set(printed) <= kept
    assert_resimulates(out, bag)
    return bag


@pytest.mark.parametrize("moment", ["before_any_end", "right_after_printed_ends", "mid_episode_after_an_end"])
def test_a_killed_simulator_leaves_every_printed_episode_in_its_bag(tmp_path: Path, moment: str) -> None:
    out = tmp_path / "bag"
    paced = moment != "right_after_printed_ends"
    with ros_environment(tmp_path) as env:
        launcher = _launch(tmp_path, env, "--episodes", "8", "--record", str(out),
                           *(["--real-time-factor", PACED] if paced else []))
        try:
            sim = _node(launcher, "aope-sim")
            if moment == "before_any_end":
                sim_log = tmp_path / "run" / "sim.log"
                wait_for(lambda: "first request" in sim_log.read_text(), 60, "the first request")
                time.sleep(1.0)
            elif moment == "right_after_printed_ends":
                _read_until(launcher, "episode 3/")
            else:
                _read_until(launcher, "episode 1/")
                time.sleep(1.0)
            os.kill(sim, signal.SIGKILL)
            launcher.communicate(timeout=60)
        finally:
            if launcher.poll() is None:
                launcher.kill()
                launcher.communicate()
    printed = _printed(tmp_path / "run")
    assert len(printed) >= {"before_any_end": 0, "right_after_printed_ends": 3, "mid_episode_after_an_end": 1}[moment]
    assert moment != "before_any_end" or not printed, printed
    bag = assert_salvage_keeps(out, printed, tmp_path)
    assert bag.damage, "the file was left unfinished"


def test_a_killed_standalone_recorder_keeps_every_episode_it_logged(tmp_path: Path) -> None:
    out = tmp_path / "bag"
    log_path = tmp_path / "recorder.log"
    segments: set[str] = set()
    ports: set[str] = set()
    with ros_environment(tmp_path) as env, log_path.open("wb") as log:
        recorder = subprocess.Popen([str(ROOT / "scripts" / "record.sh"), str(out), "--orders", "LM"], env=env,
                                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            wait_for(lambda: (out / f"{out.name}_0.mcap").exists() or recorder.poll() is not None, 60,
                     "the recorder's bag file")
            launcher = _launch(tmp_path, env, "--episodes", "6")
            try:
                wait_for(lambda: len(_LOGGED.findall(log_path.read_text())) >= 2, 60,
                         "the recorder's log of a second episode in its bag file", poll_s=0.01)
                # no supervisor of ours watched this recorder (record.sh execs it): its shared-memory files, and
                # the ports it had mapped once the launch is over, are this test's to remove
                segments, ports = own_segments(recorder.pid), mapped_ports(recorder.pid)
                os.killpg(recorder.pid, signal.SIGKILL)
                recorder.wait()
                output = launcher.communicate(timeout=120)[0]
                assert launcher.returncode == 0, output
            finally:
                if launcher.poll() is None:
                    launcher.kill()
                    launcher.communicate()
        finally:
            if recorder.poll() is None:
                os.killpg(recorder.pid, signal.SIGKILL)
                recorder.wait()
            remove_shm_left_by(segments, ports)
    logged = [(int(run), int(episode), int(seed)) for episode, seed, run in _LOGGED.findall(log_path.read_text())]
    assert len(logged) >= 2, logged
    assert_salvage_keeps(out, logged, tmp_path)

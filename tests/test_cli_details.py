"""The small things a new user meets first, each as the user meets it (real scripts and processes): help that
helps and does nothing else, short node names inside an instance, a closed pipe, serve mode from the command
line, the simulator's log naming the t_ofs in use, unknown order sets, results that name their command."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from ros_support import ROOT, ctl, make_deployment, ros_environment

from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.topics import Topics

FIRST_VALID_LM_SEED1_S = 5118.9
"""Makespan of LM seed 1 under first-valid (../shared/vectors/LM_seed1_first-valid.jsonl.gz)."""


def _script(name: str, *args: str, env: dict[str, str] | None = None,
            timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(ROOT / "scripts" / name), *args], env=env, capture_output=True, text=True,
                          timeout=timeout_s)


def test_setup_help_prints_help_and_sets_up_nothing(tmp_path: Path) -> None:
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "setup.sh", tmp_path / "scripts")
    # a copy in an empty tree: any set-up work would create tmp/.venv (with an interpreter that cannot)
    done = subprocess.run(["bash", str(tmp_path / "scripts" / "setup.sh"), "--help"], capture_output=True, text=True,
                          env={**os.environ, "AOPE_PYTHON": "false"}, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: scripts/setup.sh") and "requirements.txt" in done.stdout
    assert done.stderr == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scripts"]


def test_record_help_names_every_option_and_the_exit_codes() -> None:
    done = _script("record.sh", "--help")
    assert done.returncode == 0, done.stderr
    for part in ("usage: record.sh DIR", "--orders SPEC", "--locations FILE", "--instance /ns", "Ctrl-C",
                 "Exit codes: 0"):
        assert part in done.stdout, part


def test_an_unknown_order_set_names_the_known_ones() -> None:
    done = subprocess.run([sys.executable, "-m", "aope_trainer.evaluation.evaluate", "--orders", "XX", "--policy",
                           "random"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr == ("evaluate: --orders XX: not a known order set; expected LM, HM, generated:low-mix:SEED, "
                           "generated:high-mix:SEED or PATH.csv with --locations PATH\n")


@pytest.mark.ros
def test_a_closed_pipe_ends_the_listing_quietly(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        # `| true` closes the pipe before anything is written, as `| head` does before the rest
        done = subprocess.run(["bash", "-c", f"{ROOT}/scripts/aope_ctl.sh topics --wait-s 1 | true; "
                               "exit ${PIPESTATUS[0]}"], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stderr == "", done.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_short_names_inside_an_instance(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        deployment = make_deployment(tmp_path, env, run_id=4, instance="/a")
        try:
            deployment.start("pc", "aope_agents.ros.node", {"role": "PC", "orders": "LM", "policy": "first-valid"})
            for node in ("pc", "/aope/pc", "/a/aope/pc"):
                got = ctl(env, "--instance", "/a", "param", "get", node, "policy", "--timeout-s", "20")
                assert got.returncode == 0 and json.loads(got.stdout) == "first-valid", (node, got.stderr)
            echoed = ctl(env, "--instance", "/a", "echo", "pc/policy_info", "--timeout-s", "20")
            assert echoed.returncode == 0 and json.loads(echoed.stdout)["policy"] == "first-valid", echoed.stderr
            # a topic of another type than ours (the node's health) echoes every field
            health = ctl(env, "--instance", "/a", "echo", "/a/diagnostics", "--timeout-s", "20")
            assert health.returncode == 0, health.stderr
            [status] = json.loads(health.stdout)["status"]
            assert status["name"] == "/a/aope/pc" and status["level"] == 0, status
            assert {"key": "policy", "value": "first-valid"} in status["values"], status
            listed = ctl(env, "--instance", "/a", "topics")
            assert Topics("/a").policy_info(AgentId.PC) in listed.stdout
            assert all(line.startswith("/a/") for line in listed.stdout.splitlines()), listed.stdout
        finally:
            deployment.stop()


@pytest.mark.ros
@pytest.mark.slow
def test_serve_mode_from_the_command_line(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        launch = subprocess.Popen(["bash", str(ROOT / "scripts" / "launch.sh"), "--serve", "--episodes", "0",
                                   "--policy", "first-valid", "--run-dir", str(tmp_path / "run"), "--summary",
                                   str(tmp_path / "summary.json")], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        def sim_log_tail() -> str:  # what the ctl's error points to, in the failure's message
            log = tmp_path / "run" / "sim.log"
            return "\nsim.log ends:\n" + (log.read_text(errors="replace")[-3000:] if log.exists() else "(none)")

        try:
            asked = ctl(env, "run-episodes", "1", "2", "--timeout-s", "90", timeout_s=120)
            assert asked.returncode == 0, asked.stderr + sim_log_tail()
            # a line per end as launch prints it, counted within the request
            first, second = asked.stdout.splitlines()
            assert first == (f"episode 1/2 seed 1: makespan {FIRST_VALID_LM_SEED1_S} s (t_end 51189), 613 decisions"
                             " (FR 42 PC 169 PR1 201 PR2 201)")
            assert second.startswith("episode 2/2 seed 2: makespan "), second
            as_json = ctl(env, "run-episodes", "3", "--json", "--timeout-s", "90", timeout_s=120)
            assert as_json.returncode == 0, as_json.stderr + sim_log_tail()
            [end] = [json.loads(line) for line in as_json.stdout.splitlines()]
            assert (end["msg"], end["seed"], end["episode"]) == ("episode_end", 3, 2)  # the deployment's index
            assert launch.poll() is None  # still serving
        finally:
            launch.send_signal(signal.SIGINT)
            out, err = launch.communicate(timeout=60)
    assert launch.returncode == 0, err
    assert f"episode 1 seed 1: makespan {FIRST_VALID_LM_SEED1_S} s" in out and "episode 3 seed 3:" in out, out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [episode["seed"] for episode in summary["episodes"]] == [1, 2, 3]


@pytest.mark.ros
def test_the_simulator_log_names_the_t_ofs_in_use(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        # no agents: the node logs its configuration, waits 0.1 s for announcements and gives up
        done = subprocess.run([sys.executable, "-m", "aope_sim_node.ros.node", "--ros-args", "-p", "orders:=LM",
                               "-p", "announce_timeout_s:=0.1"], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 3, done.stderr
    assert "t_ofs=6.6," in done.stderr, done.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_the_ros_benchmarks_write_their_command_and_revision(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        for module, args in (
            ("aope_agents.bench.bench_ros", ["--episodes", "1", "--headless-episodes", "1"]),
            ("aope_trainer.bench.bench_mcap", ["--overhead-episodes", "1", "--overhead-rounds", "1",
                                               "--loss-episodes", "1", "--throughput-episodes", "1", "--repeats",
                                               "1"]),
        ):
            out = tmp_path / f"{module}.json"
            done = subprocess.run([sys.executable, "-m", module, *args, "--json", str(out)], cwd=ROOT, env=env,
                                  capture_output=True, text=True, timeout=300)
            assert done.returncode == 0, done.stderr
            figures = json.loads(out.read_text())
            assert figures["command"] == " ".join(["python", "-m", module, *args, "--json", str(out)])
            revision = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                      check=True).stdout.strip()
            assert figures["code_revision"].removesuffix("+dirty") == revision

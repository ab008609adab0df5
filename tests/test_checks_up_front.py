"""Every command checks its seeds and output paths before any work starts: one line naming the flag and its value,
exit 2, nothing created or started (the real entry points as processes). The seed rule is one for all:
0 <= S and S + N - 1 < 2^32."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from ros_support import ROOT, ros_environment

LAST_SEED = 2**32 - 1
SEED_RULE = f"episode seeds must lie in 0..{LAST_SEED} (0 <= S and S + N - 1 < 2^32)"


def _run(module: str, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    base = {**os.environ, "PYTHONPATH": str(ROOT)} if env is None else env
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=base, capture_output=True, text=True,
                          timeout=120)


def _refused(done: subprocess.CompletedProcess[str], prog: str, start: str, end: str) -> None:
    assert done.returncode == 2, done
    assert done.stdout == ""
    [line] = done.stderr.splitlines()
    assert line.startswith(f"{prog}: {start}") and line.endswith(end), line


SEEDS = [
    ("aope_trainer.evaluation.evaluate", "evaluate", ["--policy", "random", "--seed", str(LAST_SEED), "--episodes",
                                                      "2"],
     f"--seed {LAST_SEED} with --episodes 2 (last seed {2**32})"),
    ("aope_trainer.evaluation.evaluate", "evaluate", ["--policy", "random", "--seed", str(2**32), "--episodes",
                                                      "1"], f"--seed {2**32}"),
    ("aope_trainer.evaluation.evaluate", "evaluate", ["--policy", "random", "--seed", str(2**64 + 1), "--episodes",
                                                      "1"],
     f"--seed {2**64 + 1}"),
    ("aope_trainer.evaluation.evaluate", "evaluate", ["--policy", "random", "--seed", "-1", "--episodes", "1"],
     "--seed -1"),
    ("aope_trainer.data.collector", "collect", ["--seed", str(2**32), "--out", "{tmp}/bag"], f"--seed {2**32}"),
    ("aope_trainer.evaluation.trace", "trace", ["--policy", "random", "--seed", str(2**32), "--out",
                                                "{tmp}/t.jsonl.gz"], f"--seed {2**32}"),
    ("aope_trainer.evaluation.rule_sweep", "rule_sweep", ["--final-seed", str(LAST_SEED - 8), "--final-episodes",
                                                          "10", "--json", "{tmp}/sweep.json"],
     f"--final-seed {LAST_SEED - 8} with --final-episodes 10 (last seed {2**32})"),
    ("aope_agents.deploy.launch", "launch", ["--seed", str(LAST_SEED), "--episodes", "2", "--run-dir", "{tmp}/run"],
     f"--seed {LAST_SEED} with --episodes 2 (last seed {2**32})"),
]


@pytest.mark.parametrize(("module", "prog", "args", "start"), SEEDS)
def test_one_seed_rule_for_every_command(tmp_path: Path, module: str, prog: str, args: list[str], start: str) -> None:
    done = _run(module, *(arg.format(tmp=tmp_path) for arg in args))
    _refused(done, prog, start + ":", SEED_RULE)
    assert list(tmp_path.iterdir()) == []


def test_the_last_seed_is_a_seed() -> None:
    done = _run("aope_trainer.evaluation.evaluate", "--policy", "random", "--seed", str(LAST_SEED), "--episodes", "1",
                "--jobs", "1", "--no-progress")
    assert done.returncode == 0, done.stderr
    assert f"seeds {LAST_SEED}..{LAST_SEED}" in done.stdout


@pytest.mark.ros
def test_the_simulator_node_checks_the_seed_rule_before_its_first_episode(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        done = _run("aope_sim_node.ros.node", "--ros-args", "-p", f"seed:={LAST_SEED}", "-p", "episodes:=2", env=env)
    _refused(done, "aope_sim_node", f"parameter 'seed' {LAST_SEED} with parameter 'episodes' 2", SEED_RULE)


NOT_A_DIRECTORY = "{t}/missing is not an existing directory"
NOT_EMPTY = "the directory is not empty (a bag is written into a new directory)"
OUTPUTS = [
    # (module, prog, arguments, message); {t} is the test's directory: a_file, a non-empty bag/, no missing/
    ("aope_agents.deploy.launch", "launch", ["--summary", "{t}/missing/s.json"],
     "--summary {t}/missing/s.json: " + NOT_A_DIRECTORY),
    ("aope_agents.deploy.launch", "launch", ["--trace", "{t}/a_file"],
     "--trace {t}/a_file: {t}/a_file is a file, expected a directory"),
    ("aope_agents.deploy.launch", "launch", ["--record", "{t}/bag"], "--record {t}/bag: " + NOT_EMPTY),
    ("aope_agents.deploy.launch", "launch", ["--record", "{t}/bags", "--bag-per-request"],
     "--bag-per-request needs --serve and --record DIR with the composed recorder"),
    ("aope_trainer.evaluation.trace", "trace", ["--policy", "random", "--out", "{t}"],
     "--out {t}: is a directory, expected the file to write"),
    ("aope_trainer.data.collector", "collect", ["--out", "{t}/bag"], "--out {t}/bag: " + NOT_EMPTY),
    *((module, prog, [*before, "--json", "{t}/missing/r.json"], "--json {t}/missing/r.json: " + NOT_A_DIRECTORY)
      for module, prog, before in (
          ("aope_trainer.evaluation.evaluate", "evaluate", ["--policy", "random"]),
          ("aope_trainer.bench.bench_sim", "bench_sim", []),
          ("aope_trainer.bench.bench_mcap", "bench_mcap", []),
          ("aope_agents.bench.bench_ros", "bench_ros", []),
          ("aope_sim_node.recording.inspect_bag", "inspect_bag", ["{t}/bag"]),
      )),
]


@pytest.mark.parametrize(("module", "prog", "args", "message"), OUTPUTS)
def test_output_paths_are_checked_before_any_work(tmp_path: Path, module: str, prog: str, args: list[str],
                                                  message: str) -> None:
    (tmp_path / "a_file").write_text("")
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag" / "bag_0.mcap").write_text("")
    before = sorted(tmp_path.rglob("*"))
    run_dir = ["--run-dir", str(tmp_path / "run")] if prog == "launch" else []
    done = _run(module, *(arg.format(t=tmp_path) for arg in args), *run_dir)
    _refused(done, prog, message.format(t=tmp_path), message.format(t=tmp_path))
    assert sorted(tmp_path.rglob("*")) == before  # no run directory, no log, no bag, no partial file


@pytest.mark.parametrize(("args", "message"), [
    (["--real-time-factor", "-1"], "--real-time-factor must be >= 0.0, got -1.0"),
    (["--announce-timeout-s", "0"], "--announce-timeout-s must be >= 0.1, got 0.0"),
    (["--answer-timeout-s", "0.001"], "--answer-timeout-s must be >= 0.01, got 0.001"),
])
def test_launch_checks_the_simulator_options_by_the_simulator_nodes_ranges(tmp_path: Path, args: list[str],
                                                                            message: str) -> None:
    # the simulator node would refuse them only once the five processes run (its SimConfig declares the ranges)
    done = _run("aope_agents.deploy.launch", *args, "--run-dir", str(tmp_path / "run"))
    _refused(done, "launch", message, message)
    assert not (tmp_path / "run").exists()


def _dirty_repository(path: Path) -> dict[str, str]:
    """A git repository with an uncommitted change, as the environment that makes `git` in the commands use it."""
    path.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(path)]
    subprocess.run([*git, "init", "-q"], check=True)
    (path / "f").write_text("1")
    subprocess.run([*git, "add", "f"], check=True)
    subprocess.run([*git, "commit", "-qm", "f"], check=True)
    (path / "f").write_text("2")
    return {**os.environ, "PYTHONPATH": str(ROOT), "GIT_DIR": str(path / ".git"), "GIT_WORK_TREE": str(path)}


def test_committed_results_come_from_committed_code(tmp_path: Path) -> None:
    env = _dirty_repository(tmp_path / "repo")
    target = ROOT / "aope_trainer" / "results" / "test_dirty_refused.json"
    try:
        done = _run("aope_trainer.bench.bench_sim", "--json", str(target), env=env)
        _refused(done, "bench_sim", f"--json {target}: results committed in aope_trainer/results/ must come from "
                 "committed code, but the revision is ", "+dirty (commit first)")
        assert not target.exists()
    finally:
        target.unlink(missing_ok=True)


def test_bench_ros_refuses_a_policy_that_does_not_fit_an_order_set_before_any_launch() -> None:
    # an LM checkpoint fits LM only: said before the LM runs, not as a traceback after them
    done = _run("aope_agents.bench.bench_ros", "--policy", "ckpt:aope_trainer/results/training/cdsc-lm-s1@best")
    _refused(done, "bench_ros", "checkpoint aope_trainer/results/training/cdsc-lm-s1/checkpoints/best was trained on "
             "LM", "global state 320)")

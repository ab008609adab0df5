"""train.sh end to end, as real processes on the `tiny` preset: every framework trains, logs and checkpoints; its
checkpoints serve as policies; --resume after a real interruption equals an uninterrupted run; --from takes only
bags of the run's current policies; Ray workers give the process pool's log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from aope_agents.learned.checkpoint import read_checkpoint
from aope_sim_node.recording.bag_episodes import REPLAY_METADATA
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import Dimensions
from aope_trainer.data.dataset import read_dataset
from aope_trainer.ppo.config import FRAMEWORKS, make_config
from aope_trainer.ppo.learner import Learner
from aope_trainer.train.log import TIMING_COLUMNS, read_log

REPO_ROOT = Path(__file__).resolve().parents[1]


def script(name: str, *args: object) -> list[str]:
    return ["bash", str(REPO_ROOT / "scripts" / f"{name}.sh"), *map(str, args)]


def run(name: str, *args: object, expect: int = 0, timeout: float = 300, env: dict[str, str] | None = None
        ) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(script(name, *args), cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout,
                            env=env)
    assert result.returncode == expect, f"{name} exited {result.returncode}:\n{result.stdout}\n{result.stderr}"
    return result


def train(out: Path, *args: object, framework: str = "cdsc", iterations: int = 3, expect: int = 0,
          env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return run("train", "--framework", framework, "--orders", "LM", "--preset", "tiny", "--iterations", iterations,
               "--seed", 3, "--out", out, "--workers", 1, "--no-progress", *args, expect=expect, env=env)


def critic_losses(bag: Path, framework: str, checkpoint: Path) -> tuple[float, float]:
    """Mean squared error of the run's critics on a bag's returns: at initialisation (a learner of the run's seed)
    and with the checkpoint's critics."""
    learner = Learner(framework, Dimensions(load_orders("LM")), make_config(framework, "tiny"), seed=3)
    prepared, _ = learner.prepare(read_dataset(bag))

    def loss() -> float:
        with torch.no_grad():
            return float(np.mean([torch.mean((learner.nets.critics[key](torch.from_numpy(data.inputs)).squeeze(-1)
                                              - torch.from_numpy(data.returns)) ** 2).item()
                                  for key, data in prepared.critics.items()]))

    before = loss()
    saved = read_checkpoint(checkpoint)
    learner.load_weights(saved.actors, saved.critics)
    return before, loss()


def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{key: value for key, value in row.items() if key not in TIMING_COLUMNS} for row in rows]


@pytest.mark.parametrize("framework", FRAMEWORKS)
def test_each_framework_trains_logs_and_checkpoints(tmp_path: Path, framework: str) -> None:
    out = tmp_path / "run"
    train(out, "--keep-bags", framework=framework, iterations=4)
    rows = read_log(out / "log.csv")
    assert [int(row["iteration"]) for row in rows] == [1, 2, 3, 4]
    assert all(int(row["episodes"]) == 4 and float(row["makespan_mean_s"]) > 2000 for row in rows)
    variance = "critic_explained_variance" if framework.startswith("cdsc") else "PR2_explained_variance"
    for column in ("makespan_std_s", "return_mean", "iter_s", "collect_s", "write_s", "read_s", "update_s",
                   "FR_actor_loss", "PC_clip_frac", "PR1_approx_kl", variance):
        assert all(row[column] != "" for row in rows), column
    checkpoints = out / "checkpoints"
    assert {path.name for path in checkpoints.iterdir()} >= {"latest", "best", "iter_000001", "iter_000004"}
    assert sorted(path.name for path in (out / "bags").iterdir()) == [f"iter_00000{i}" for i in range(1, 5)]
    # the critics read back from the last checkpoint fit the last iteration's returns better than at the start
    # (ILLR's and ILGR's FR returns are ~1e5 s-scaled sums (Q4), so theirs fall by little in 4 tiny iterations)
    before, after = critic_losses(out / "bags" / "iter_000004", framework, checkpoints / "latest")
    assert after < before, (before, after)
    assert (out / "tb").is_dir() and any((out / "tb").iterdir())
    # the checkpoint is a policy: evaluate it (sampled and greedy) through the registry
    result = run("evaluate", "--orders", "LM", "--policy", f"ckpt:{out}", "--episodes", 2, "--jobs", 1,
                 "--no-progress")
    assert f"{framework}:LM@" in result.stdout
    run("evaluate", "--orders", "LM", "--policy", f"ckpt:{out}@iter=1:greedy", "--episodes", 1, "--jobs", 1,
        "--no-progress")


def test_resume_after_an_interruption_equals_an_uninterrupted_run(tmp_path: Path) -> None:
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    train(whole, iterations=5)
    process = subprocess.Popen(script("train", "--framework", "cdsc", "--orders", "LM", "--preset", "tiny",
                                      "--iterations", 5, "--seed", 3, "--out", cut, "--workers", 1, "--no-progress"),
                               cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.monotonic() + 240
    while not ((cut / "log.csv").exists() and len(read_log(cut / "log.csv")) >= 2):
        assert process.poll() is None and time.monotonic() < deadline, "the run ended before it could be cut"
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)  # no clean-up of any kind: the machine "went away"
    process.wait()
    assert len(read_log(cut / "log.csv")) < 5
    train(cut, "--resume", iterations=5)
    assert without_timing(read_log(cut / "log.csv")) == without_timing(read_log(whole / "log.csv"))


def _children(pid: int) -> set[int]:
    return {int(child) for task in Path(f"/proc/{pid}/task").iterdir()
            for child in (task / "children").read_text().split()}


def test_sigterm_stops_a_background_run_cleanly_with_its_workers(tmp_path: Path) -> None:
    """As `nohup train.sh … &` starts it: SIGINT ignored, so SIGTERM is how it is stopped."""
    out = tmp_path / "run"
    process = subprocess.Popen(script("train", "--framework", "illr", "--orders", "LM", "--preset", "tiny",
                                      "--iterations", 50, "--seed", 3, "--out", out, "--workers", 2, "--no-progress"),
                               cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 240
    while not ((out / "log.csv").exists() and len(read_log(out / "log.csv")) >= 1):
        assert process.poll() is None and time.monotonic() < deadline, "the run ended before it could be stopped"
        time.sleep(0.05)
    workers = _children(process.pid)  # bash exec'd python: the process is the trainer
    assert workers
    process.send_signal(signal.SIGINT)  # ignored, as in the background
    time.sleep(1.0)
    assert process.poll() is None
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 143 and "interrupted; continue with --resume" in err, err
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{pid}").exists() for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(Path(f"/proc/{pid}").exists() for pid in workers), "a worker outlived its run"
    rows = read_log(out / "log.csv")
    assert read_checkpoint(out / "checkpoints" / "latest").meta.iteration >= int(rows[-1]["iteration"]) - 1


def test_an_existing_run_needs_resume_and_resume_needs_a_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = train(out, "--resume", iterations=1, expect=2)
    assert "nothing to resume" in result.stderr and not (out / "log.csv").exists()
    train(out, iterations=1)
    result = train(out, iterations=2, expect=2)
    assert "--resume" in result.stderr and len(read_log(out / "log.csv")) == 1


def test_from_bags_takes_only_the_runs_current_policies(tmp_path: Path) -> None:
    out, bags = tmp_path / "run", tmp_path / "bags"
    train(out, iterations=1)
    run("collect", "--orders", "LM", "--policy", f"ckpt:{out}", "--episodes", 3, "--seed", 500, "--out",
        bags / "a_current")
    train(out, "--resume", "--from", bags, iterations=2)
    rows = read_log(out / "log.csv")
    assert [int(row["iteration"]) for row in rows] == [1, 2] and int(rows[1]["episodes"]) == 3
    # the run moved on: the same bag is now off-policy, and so is any other policy's
    run("collect", "--orders", "LM", "--policy", "random", "--episodes", 1, "--seed", 9, "--out", bags / "b_random")
    result = train(out, "--resume", "--from", bags, iterations=3, expect=2)
    assert "not by the run's current policy" in result.stderr and "PPO learns on-policy" in result.stderr
    assert len(read_log(out / "log.csv")) == 2


@pytest.mark.slow
def test_ray_workers_give_the_process_pools_log(tmp_path: Path) -> None:
    processes, ray = tmp_path / "processes", tmp_path / "ray"
    train(processes, "--workers", 2, iterations=2)
    train(ray, "--workers", 2, "--ray", "local", iterations=2)
    assert without_timing(read_log(ray / "log.csv")) == without_timing(read_log(processes / "log.csv"))


@pytest.mark.ros
def test_from_a_bag_recorded_over_ros_with_the_runs_checkpoint(tmp_path: Path) -> None:
    """A deployment running the run's latest checkpoint records a bag (launch.sh --record); train.sh --from takes
    it as the next iteration's data."""
    from ros_support import module_command, ros_environment, run_launch

    out, bags = tmp_path / "run", tmp_path / "bags"
    train(out, iterations=1)
    with ros_environment(tmp_path) as env:
        code, output, _ = run_launch(
            module_command("aope_agents.deploy.launch", "--orders", "LM", "--seed", "700", "--episodes", "2",
                           "--policy", f"ckpt:{out}", "--record", str(bags / "ros_bag"),
                           "--run-dir", str(tmp_path / "ros_run")), env, timeout_s=180.0)
    assert code == 0, output
    # the bag names the policies' source (an independent reader: the mcap library) in its last replay record (the
    # first, written before any episode, holds the order data's)
    (mcap_file,) = (bags / "ros_bag").glob("*.mcap")
    with mcap_file.open("rb") as stream:
        *_, replay = (record for record in make_reader(stream).iter_metadata() if record.name == REPLAY_METADATA)
    provenance = json.loads(replay.metadata["policy_provenance"])
    assert set(provenance) == {"FR", "PC", "PR1", "PR2"}
    for entry in provenance.values():
        assert entry["spec"] == f"ckpt:{out}" and entry["path"].endswith("checkpoints/latest")
        assert entry["policy_id"].startswith("cdsc:LM@")
    train(out, "--resume", "--from", bags, iterations=2)
    rows = read_log(out / "log.csv")
    assert [int(row["iteration"]) for row in rows] == [1, 2] and int(rows[1]["episodes"]) == 2


@pytest.mark.ros
def test_collect_ros_gives_the_headless_log_with_one_deployment_and_a_bag_per_iteration(tmp_path: Path) -> None:
    """--collect ros: one serving deployment stays up for both iterations, its agents take the second iteration's
    checkpoint as their `policy` parameter, the recorder closes one bag per request; the episodes, and so the
    log, are those of headless collection."""
    from ros_support import ros_environment

    headless, ros = tmp_path / "headless", tmp_path / "ros"
    train(headless, iterations=2)
    with ros_environment(tmp_path) as env:
        train(ros, "--collect", "ros", "--keep-bags", iterations=2, env=env)
    assert without_timing(read_log(ros / "log.csv")) == without_timing(read_log(headless / "log.csv"))
    first, second = (read_dataset(ros / "bags" / f"iter_00000{i}") for i in (1, 2))
    assert len(first.episodes) == len(second.episodes) == 4
    policies = [set(np.asarray(data.agents[0].policy, dtype=object).tolist()) for data in (first, second)]
    assert len(policies[0]) == len(policies[1]) == 1 and policies[0] != policies[1]
    (deployment,) = (ros / "ros").iterdir()  # one deployment for the run
    sim_log = (deployment / "logs" / "sim.log").read_text()
    assert "request 1 done" in sim_log and "request 2 done" in sim_log
    assert sim_log.count("announced policy") == 8  # four at the start, four after the swap
    assert "SIGINT received" in (deployment / "logs" / "launch.log").read_text()
    assert not (deployment / "bags").exists() and not (deployment / "acting").exists()

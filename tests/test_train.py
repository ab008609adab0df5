"""train.sh end to end, as real processes on the `tiny` preset: every framework trains, logs and checkpoints; its
checkpoints serve as policies; --resume after a real interruption equals an uninterrupted run and refuses changed
settings; run.json records a segment per call, also for a run.json written before segments; Ctrl-C to the process
group and SIGTERM stop a run with one line; outputs are checked up front; --from takes only bags of the run's current
policies, from a new run on; Ray workers give the process pool's log."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from aope_agents.learned.checkpoint import read_checkpoint
from aope_sim_node.recording.replay_data import REPLAY_METADATA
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
    """Killed (kill -9) with checkpoints/latest written every 2 iterations: the resume drops the rows after it and
    trains them again; that call's end writes latest at 5 (from the copy of its state), from which the next call
    goes on to the uninterrupted run's log; run.json holds a segment per call, each with its range."""
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    train(whole, iterations=6)
    process = subprocess.Popen(script("train", "--framework", "cdsc", "--orders", "LM", "--preset", "tiny",
                                      "--iterations", 5, "--seed", 3, "--out", cut, "--workers", 1, "--no-progress",
                                      "--latest-every", 2),
                               cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.monotonic() + 240
    while not ((cut / "log.csv").exists() and len(read_log(cut / "log.csv")) >= 3):
        assert process.poll() is None and time.monotonic() < deadline, "the run ended before it could be cut"
        time.sleep(0.02)
    os.killpg(process.pid, signal.SIGKILL)  # no clean-up of any kind: the machine "went away"
    process.wait()
    # seen at 3 rows, killed well within the next iteration: the row after latest is lost
    rows, latest = len(read_log(cut / "log.csv")), read_checkpoint(cut / "checkpoints" / "latest").meta.iteration
    assert (rows, latest) in ((3, 2), (4, 2), (4, 4)), (rows, latest)
    train(cut, "--resume", iterations=5)
    assert read_checkpoint(cut / "checkpoints" / "latest").meta.iteration == 5  # the call's end writes it
    train(cut, "--resume", iterations=6)
    assert without_timing(read_log(cut / "log.csv")) == without_timing(read_log(whole / "log.csv"))
    assert_log_format(read_log(whole / "log.csv"))
    recorded = json.loads((cut / "run.json").read_text())
    revision = read_checkpoint(cut / "checkpoints" / "latest").meta.code_revision
    assert [(s["first_iteration"], s["last_iteration"], s["code_revision"]) for s in recorded["segments"]] == [
        (1, 2, revision), (3, 5, revision), (6, 6, revision)]
    assert "--latest-every 2" in recorded["segments"][0]["command"] and "--resume" in recorded["segments"][1]["command"]
    assert [entry["iteration"] for entry in recorded["resumes"]] == [2, 5]


def _first_plateau(rows: list[dict[str, str]], window: int) -> int | None:
    """The issue's rule, recomputed from a log: the first evaluation i >= 2W whose best held-out makespan so far is
    above 0.995 times the best by i - W."""
    evaluations = {int(row["iteration"]): float(row["eval_makespan_mean_s"]) for row in rows}
    for i in sorted(at for at in evaluations if at >= 2 * window):
        best, before = (min(v for at, v in evaluations.items() if at <= j) for j in (i, i - window))
        if best > 0.995 * before:
            return i
    return None


def test_early_stop_ends_a_run_at_its_plateau_and_a_resume_keeps_it(tmp_path: Path) -> None:
    """--early-stop 2 with an evaluation every iteration: the run ends at the first iteration the rule holds (seed 4
    plateaus at once, its first evaluation staying the best), run.json says why; a resume with the same W stops at
    once, one with another W trains on under its rule, one without --early-stop trains on and drops the entry."""
    out, evaluated = tmp_path / "run", ("--seed", 4, "--eval-every", 1, "--eval-episodes", 8)  # (the later --seed)
    first = train(out, *evaluated, "--early-stop", 2, iterations=8)
    rows = read_log(out / "log.csv")
    stop = _first_plateau(rows, 2)
    assert stop is not None and int(rows[-1]["iteration"]) == stop < 8, [r["eval_makespan_mean_s"] for r in rows]
    assert f"train: early stop at iteration {stop}: best held-out makespan" in first.stdout, first.stdout
    assert read_checkpoint(out / "checkpoints" / "latest").meta.iteration == stop
    recorded = json.loads((out / "run.json").read_text())["early_stop"]
    assert (recorded["iteration"], recorded["window"]) == (stop, 2)
    assert recorded["best_s"] == min(float(row["eval_makespan_mean_s"]) for row in rows)

    again = train(out, "--resume", *evaluated, "--early-stop", 2, iterations=8)
    assert f"stopped early at iteration {stop} already" in again.stdout and len(read_log(out / "log.csv")) == stop
    train(out, "--resume", *evaluated, "--early-stop", 3, iterations=8)
    rows = read_log(out / "log.csv")
    assert stop < int(rows[-1]["iteration"]) == _first_plateau(rows, 3) < 8
    train(out, "--resume", *evaluated, iterations=8)
    assert len(read_log(out / "log.csv")) == 8
    assert "early_stop" not in json.loads((out / "run.json").read_text())


def test_a_run_json_written_before_segments_resumes_with_them(tmp_path: Path) -> None:
    """A run trained in three calls, its run.json as written before segments (the first revision and a list of
    resumes: today's fields but segments), resumes for one more iteration: its segments are derived from its
    resumes, this call's appended, ending at the iteration its latest checkpoint holds."""
    out = tmp_path / "run"
    for call, iterations in enumerate((2, 3, 4)):
        train(out, *(("--resume",) if call else ()), iterations=iterations)
    before = json.loads((out / "run.json").read_text())
    before.pop("segments")  # what a run.json written before segments lacks
    (out / "run.json").write_text(json.dumps(before, indent=1))
    start = read_checkpoint(out / "checkpoints" / "latest").meta.iteration
    train(out, "--resume", iterations=start + 1)
    assert int(read_log(out / "log.csv")[-1]["iteration"]) == start + 1
    assert read_checkpoint(out / "checkpoints" / "latest").meta.iteration == start + 1
    after = json.loads((out / "run.json").read_text())
    calls = [(0, before["code_revision"], before["command"]),
             *((r["iteration"], r["code_revision"], r["command"]) for r in before["resumes"])]
    assert [iteration for iteration, _, _ in calls] == [0, 2, 3]
    ends = [iteration for iteration, _, _ in calls[1:]] + [start]
    revision = read_checkpoint(out / "checkpoints" / "latest").meta.code_revision
    assert after["segments"] == [
        *({"first_iteration": first + 1, "last_iteration": end, "code_revision": rev, "command": command}
          for (first, rev, command), end in zip(calls, ends)),
        {"first_iteration": start + 1, "last_iteration": start + 1, "code_revision": revision,
         "command": after["resumes"][-1]["command"]}]
    assert after["resumes"][:-1] == before["resumes"] and after["resumes"][-1]["iteration"] == start
    assert {key: after[key] for key in before if key not in ("config", "resumes")} == {
        key: before[key] for key in before if key not in ("config", "resumes")}


def assert_log_format(rows: list[dict[str, str]]) -> None:
    """log.csv's numbers: wall seconds to 3 decimals, integers as such, every other number as %.7g."""
    for row in rows:
        for column, cell in row.items():
            if cell == "" or column in ("iteration", "episodes", "transitions"):
                continue
            expected = f"{float(cell):.3f}" if column in TIMING_COLUMNS else f"{float(cell):.7g}"
            assert cell == expected, (column, cell)


def test_log_reformat_rewrites_an_older_log_in_the_format(tmp_path: Path) -> None:
    """The logs written before the format (repr of each float) are rewritten in it, rows and columns unchanged."""
    log = tmp_path / "log.csv"
    log.write_text("iteration,episodes,makespan_mean_s,eval_makespan_mean_s,FR_approx_kl,critic_loss,iter_s\n"
                   "1,64,3012.3484375,,1.2345678901234e-05,1723456789.25,2.71828182\n"
                   "2,64,2999.0,2950.125,0.0,123.0,3.0\n")
    subprocess.run([sys.executable, "-m", "aope_trainer.train.log", "--reformat",
                    str(log)], cwd=REPO_ROOT, check=True, timeout=60)
    assert log.read_text() == ("iteration,episodes,makespan_mean_s,eval_makespan_mean_s,FR_approx_kl,critic_loss,"
                               "iter_s\n1,64,3012.348,,1.234568e-05,1.723457e+09,2.718\n"
                               "2,64,2999,2950.125,0,123,3.000\n")
    assert_log_format(read_log(log))


def _children(pid: int) -> set[int]:
    """The children of every thread of `pid` (any thread may start one; forkserver.children reads only the main
    thread's, which its fork server's nodes are)."""
    children: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            children.update(int(child) for child in (task / "children").read_text().split())
        except OSError:  # a thread ended meanwhile
            pass
    return children


def _terminal_signals() -> None:
    """SIGINT as a terminal's foreground job has it, even when this suite runs where it is ignored (a job started
    with `&` by a non-interactive shell), which train.sh keeps, as `nohup … &` wants"""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # it ended meanwhile (gone, or exiting as it is read: ProcessLookupError)
        return b""


def test_sigterm_stops_a_background_run_cleanly_with_its_workers(tmp_path: Path) -> None:
    """As `nohup train.sh … &` starts it: SIGINT ignored, so SIGTERM is how it is stopped."""
    out = tmp_path / "run"
    process = subprocess.Popen(script("train", "--framework", "illr", "--orders", "LM", "--preset", "tiny",
                                      "--iterations", 50, "--seed", 3, "--out", out, "--workers", 2, "--no-progress",
                                      "--latest-every", 50),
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
    assert process.returncode == 143 and err.splitlines() == [f"train: interrupted; continue with --resume --out {out}"], err
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{pid}").exists() for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(Path(f"/proc/{pid}").exists() for pid in workers), "a worker outlived its run"
    rows = read_log(out / "log.csv")
    # latest is due only at iteration 50: the stop writes it at the last row
    assert read_checkpoint(out / "checkpoints" / "latest").meta.iteration == int(rows[-1]["iteration"])


def _files(directory: Path) -> dict[str, bytes]:
    return {str(path.relative_to(directory)): path.read_bytes() for path in sorted(directory.rglob("*"))
            if path.is_file()}


def _checkpoints_as_promised(out: Path) -> int:
    """The run's latest iteration, after checking that the log has exactly its rows and that every periodic
    checkpoint up to it exists (every iteration for `tiny`)."""
    latest = read_checkpoint(out / "checkpoints" / "latest").meta.iteration
    rows = read_log(out / "log.csv") if (out / "log.csv").exists() else []
    assert [int(row["iteration"]) for row in rows] == list(range(1, latest + 1))
    missing = [i for i in range(1, latest + 1) if not (out / "checkpoints" / f"iter_{i:06d}").is_dir()]
    assert not missing, f"latest is at {latest} without iter_N for N in {missing}"
    return latest


def test_ctrl_c_to_the_process_group_stops_cleanly_at_any_moment(tmp_path: Path) -> None:
    """A terminal's Ctrl-C is SIGINT to the whole process group, the pool's workers too. Sent as the workers start
    (their imports), right as an iteration's row is written (its checkpoints follow), and mid-iteration: each time
    one line with the resume hint, exit 130, and the next --resume finds every promised checkpoint."""
    out = tmp_path / "run"
    log = out / "log.csv"

    def size() -> int:
        return log.stat().st_size if log.exists() else 0

    def workers_starting(process: subprocess.Popen[str], _: int) -> bool:
        """A collection worker exists (its interpreter importing): not just any child, such as a git call's fork"""
        return any(b"spawn_main" in _cmdline(child) for child in _children(process.pid))

    def row_written(_: subprocess.Popen[str], before: int) -> bool:
        return size() > before

    row_seen: list[float] = []

    def mid_iteration(_: subprocess.Popen[str], before: int) -> bool:  # 0.3 s after a row: collecting the next
        if size() > before and not row_seen:
            row_seen.append(time.monotonic())
        return bool(row_seen) and time.monotonic() - row_seen[0] > 0.3

    for moment in (workers_starting, row_written, mid_iteration):
        resume = ("--resume",) if out.exists() else ()
        process = subprocess.Popen(script("train", "--framework", "cdsc", "--orders", "LM", "--preset", "tiny",
                                          "--iterations", 50, "--seed", 3, "--out", out, "--workers", 2,
                                          "--no-progress", *resume),
                                   cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                   start_new_session=True, preexec_fn=_terminal_signals)
        try:
            before = size()
            deadline = time.monotonic() + 120
            while not moment(process, before):
                assert process.poll() is None and time.monotonic() < deadline, (moment.__name__, process.stderr.read())
                time.sleep(0.002)
            os.killpg(process.pid, signal.SIGINT)
            _, err = process.communicate(timeout=60)
        finally:  # a failed wait must not leave the run behind for later tests to trip over
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGKILL)
                process.communicate()
        assert process.returncode == 130, (moment.__name__, process.returncode, err)
        assert err.splitlines() == [f"train: interrupted; continue with --resume --out {out}"], (moment.__name__, err)
        _checkpoints_as_promised(out)
    assert _checkpoints_as_promised(out) >= 1


def test_resume_refuses_changed_settings_with_a_line_each_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    train(out, iterations=1)
    before = _files(out)
    result = train(out, "--resume", "--preset", "paper", "--lam", 0.3, "--eval-every", 5, "--eval-episodes", 8,
                   "--iterations", 0, expect=2)
    lines = result.stderr.splitlines()
    assert len(lines) == 5 and all(line.startswith("train: --resume: ") for line in lines), result.stderr
    for flag, value, ran in (("--preset", "paper", "tiny"), ("--lam", 0.3, 0.75), ("--eval-every", 5, 0),
                             ("--eval-episodes", 8, 64)):
        assert any(f"{flag} {value} differs from the run's {ran}" in line for line in lines), (flag, result.stderr)
    assert any("--iterations 0 is below the run's 1" in line for line in lines), result.stderr
    assert _files(out) == before


def test_outputs_are_checked_before_anything_is_written(tmp_path: Path) -> None:
    a_file, stranger, empty = tmp_path / "notes.txt", tmp_path / "notes", tmp_path / "empty"
    a_file.write_text("mine")
    stranger.mkdir()
    (stranger / "todo.txt").write_text("mine")
    empty.mkdir()
    for out in (a_file, stranger):
        result = train(out, iterations=1, expect=2)
        assert result.stderr.splitlines() == [f"train: --out {out}: neither a new or empty directory nor a run (a"
                                              f" new run needs one of its own)"], result.stderr
    assert a_file.read_text() == "mine" and _files(stranger) == {"todo.txt": b"mine"}
    result = train(tmp_path / "run", "--from", empty, iterations=1, expect=2)
    assert result.stderr.splitlines() == [f"train: --from {empty}: neither a bag nor a directory of bags"]
    assert not (tmp_path / "run").exists()


def test_from_a_new_run_one_bag_per_call_and_only_the_runs_current_policies(tmp_path: Path) -> None:
    """The README's loop: --iterations 0 makes the run's first checkpoint, collect.sh records a bag with it, and
    each --resume --from BAG --iterations N+1 trains on one bag. A bag of another policy refuses a new run without
    leaving anything behind; a later one, off-policy once the run has moved on, stops it with the resume hint,
    keeping what it trained."""
    out, bags, foreign, empty = tmp_path / "run", tmp_path / "bags", tmp_path / "foreign", tmp_path / "empty"
    run("collect", "--orders", "LM", "--policy", "random", "--episodes", 1, "--seed", 9, "--out", foreign / "random")
    empty.mkdir()
    result = train(empty, "--from", foreign, iterations=1, expect=2)
    assert len(result.stderr.splitlines()) == 1 and "not by the run's current policy" in result.stderr
    assert "PPO learns on-policy" in result.stderr and empty.is_dir() and not any(empty.iterdir())
    train(out, iterations=0)
    assert read_checkpoint(out / "checkpoints" / "latest").meta.iteration == 0 and not (out / "log.csv").exists()
    run("collect", "--orders", "LM", "--policy", f"ckpt:{out}", "--episodes", 2, "--seed", 500, "--out", bags / "a")
    shutil.copytree(bags / "a", bags / "b")  # recorded with iteration 0's policies: iteration 2 refuses it
    result = train(out, "--resume", "--from", bags, iterations=2, expect=2)
    (line,) = result.stderr.splitlines()
    assert "not by the run's current policy" in line and line.endswith(f"; continue with --resume --out {out}")
    assert _checkpoints_as_promised(out) == 1
    run("collect", "--orders", "LM", "--policy", f"ckpt:{out}", "--episodes", 3, "--seed", 600, "--out",
        tmp_path / "next")
    # the same settings (λ as the preset's), and the ones a resume may change
    train(out, "--resume", "--from", tmp_path / "next", "--lam", 0.75, "--workers", 2, "--keep-bags", iterations=2)
    rows = read_log(out / "log.csv")
    assert [(int(row["iteration"]), int(row["episodes"])) for row in rows] == [(1, 2), (2, 3)]
    assert _checkpoints_as_promised(out) == 2
    recorded = json.loads((out / "run.json").read_text())
    assert recorded["config"]["iterations"] == 2 and recorded["config"]["workers"] == 2
    assert [entry["iteration"] for entry in recorded["resumes"]] == [0, 1]


def test_an_existing_run_needs_resume_and_resume_needs_a_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = train(out, "--resume", iterations=1, expect=2)
    assert "nothing to resume" in result.stderr and not (out / "log.csv").exists()
    train(out, iterations=1)
    result = train(out, iterations=2, expect=2)
    assert "--resume" in result.stderr and len(read_log(out / "log.csv")) == 1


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

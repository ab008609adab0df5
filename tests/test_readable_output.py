"""Output a person can read, as the user meets it (real scripts and processes): every script's usage line names
the script, evaluate.sh's table is as wide as its content, swap_study.sh shows its specs whole, collect.sh and
launch.sh count episodes alike from 1, a truncated checkpoint is one line, and a paced episode shows its
progress on stderr while stdout keeps one line per episode."""

from __future__ import annotations

import importlib
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from ros_support import ROOT, ros_environment

from aope_sim_node.recording.bag_episodes import read_episodes

_OWN_HELP = {"_common.sh": "sourced by the others", "setup.sh": "its own test (test_cli_details)",
             "test.sh": "pytest's help"}
"""Scripts whose --help is not a command's usage line."""
_EXEC_MODULE = re.compile(r'^exec "\$PY" -m ([\w.]+) "\$@"$', re.M)


def _script(name: str, *args: str | Path, env: dict[str, str] | None = None,
            timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(ROOT / "scripts" / name), *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=timeout_s)


def test_every_script_help_names_the_script(capsys: pytest.CaptureFixture[str]) -> None:
    """A script that only runs `python -m MODULE "$@"` of a module with a main is that main (called here: one
    interpreter's imports instead of eighteen); the others run as they are."""
    for script in sorted((ROOT / "scripts").glob("*.sh")):
        if script.name in _OWN_HELP:
            continue
        module = _EXEC_MODULE.search(script.read_text())
        main = getattr(importlib.import_module(module.group(1)), "main", None) if module else None
        if main is None:  # a script of its own, or a package's __main__ (which runs when imported)
            done = _script(script.name, "--help")
            code, out = done.returncode, done.stdout
        else:
            with pytest.raises(SystemExit) as exited:
                main(["--help"])
            code, out = exited.value.code, capsys.readouterr().out
        assert code == 0, script.name
        assert out.startswith(f"usage: {script.name} "), (script.name, out[:80])


def _columns_end(line: str) -> list[int]:
    """Where each column of a right-aligned table line ends."""
    return [match.end() for match in re.finditer(r"\S+", line)]


def test_evaluate_shows_each_agents_policy_on_a_line_and_a_table_as_wide_as_its_content() -> None:
    spec = "default=first-valid,pc=P7"  # per agent: 'fr=first-valid,pc=P7,pr1=first-valid,pr2=first-valid'
    done = _script("evaluate.sh", "--orders", "LM", "--policy", spec, "--episodes", "1", "--jobs", "1",
                   "--no-progress")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[1:6] == [f"policy {spec}, per agent:", "  FR  first-valid", "  PC  P7", "  PR1 first-valid",
                          "  PR2 first-valid"], done.stdout
    header, row = lines[6:]
    assert header.split() == ["policy", "episodes", "mean_s", "±", "std_s", "min_s", "max_s"]
    assert row.split()[:2] == [spec, "1"]
    # the numbers stand under their headings ('± std_s' is one heading)
    assert _columns_end(row)[1:] == [end for end in _columns_end(header)[1:] if header[end - 1] != "±"]


def test_swap_study_shows_every_spec_whole() -> None:
    base, swap = "random:123456789", "random:987654321"  # specs of 43 to 45 characters for the swapped agents
    done = _script("swap_study.sh", "--orders", "LM", "--base", base, "--swap", swap, "--episodes", "2",
                   "--jobs", "1", "--no-progress")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[1:3] == [f"base {base}", f"swap {swap}"], done.stdout
    assert lines[3].startswith("swapped ") and lines[3].endswith(" spec"), lines[3]
    specs = [base, *(f"default={base},{agent}={swap}" for agent in ("fr", "pc", "pr1", "pr2")), swap]
    rows = lines[4:]
    assert [row.split()[0] for row in rows] == ["none", "FR", "PC", "PR1", "PR2", "all"]
    for row, spec in zip(rows, specs, strict=True):
        assert row.endswith(f"  {spec}"), (row, spec)
    # the spec column starts at one place in every row
    assert len({row.rindex("  ") for row in rows}) == 1, done.stdout


def test_a_truncated_checkpoint_is_refused_in_one_line_naming_the_file(tmp_path: Path) -> None:
    checkpoint = tmp_path / "cdsc_LM"
    shutil.copytree(ROOT / "aope_agents" / "learned" / "bundled" / "cdsc_LM", checkpoint)
    actor = checkpoint / "actor_PC.pt"
    actor.write_bytes(actor.read_bytes()[:3000])  # as a copy cut short leaves it
    done = _script("evaluate.sh", "--orders", "LM", "--policy", f"ckpt:{checkpoint}", "--episodes", "1",
                   "--no-progress")
    assert done.returncode == 2
    assert done.stderr == f"evaluate: {actor}: truncated or corrupt (3000 bytes, not a whole PyTorch file)\n"
    assert done.stdout == ""


_EPISODE_LINE = re.compile(r"episode (\d+)/(\d+) seed (\d+): makespan [0-9.]+ s \(t_end \d+\), \d+ decisions "
                           r"\(FR \d+ PC \d+ PR1 \d+ PR2 \d+\)")


@pytest.mark.ros
def test_collect_and_launch_count_episodes_alike_from_one(tmp_path: Path) -> None:
    args = ["--orders", "LM", "--policy", "first-valid", "--episodes", "2", "--seed", "4"]
    collected = _script("collect.sh", *args, "--out", tmp_path / "bag")
    assert collected.returncode == 0, collected.stderr
    with ros_environment(tmp_path) as env:
        launched = _script("launch.sh", *args, "--run-dir", tmp_path / "run", env=env)
    assert launched.returncode == 0, launched.stderr
    collect_lines = collected.stdout.splitlines()[:2]
    assert [_EPISODE_LINE.fullmatch(line).groups() for line in collect_lines] == [  # type: ignore[union-attr]
        ("1", "2", "4"), ("2", "2", "5")], collected.stdout
    # launch's lines say the same, then its ROS figures
    assert [line.split(", wall ")[0] for line in launched.stdout.splitlines()] == collect_lines
    assert "running" not in launched.stderr  # fast lockstep episodes show no progress
    assert [record.uid[1] for record in read_episodes(tmp_path / "bag").episodes] == [0, 1]  # the bag's index


@pytest.mark.ros
def test_a_paced_episode_shows_its_sim_time_on_stderr(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        # about 10 s of wall time: LM seed 1 lasts 5119 sim s under first-valid
        done = _script("launch.sh", "--episodes", "1", "--policy", "first-valid", "--real-time-factor", "500",
                       "--run-dir", tmp_path / "run", env=env)
    assert done.returncode == 0, done.stderr
    [line] = done.stdout.splitlines()
    assert _EPISODE_LINE.match(line), line
    progress = re.findall(r"^episode 1/1 seed 1: running, sim (\d+) s \(wall (\d+) s\)$", done.stderr, re.M)
    assert progress, done.stderr
    assert all(0 < int(sim_s) < 5119 and 5 <= int(wall_s) <= 10 for sim_s, wall_s in progress), progress

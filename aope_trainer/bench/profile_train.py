"""Where a training iteration's CPU time goes: py-spy over a real run (train.sh) or bench_train.sh, its samples
sorted into the parts of an iteration, in CPU seconds per iteration and shares.

    python -m aope_trainer.bench.profile_train --out PREFIX [--rate 20] -- scripts/train.sh --framework cdsc ...
    python -m aope_trainer.bench.profile_train --raw PREFIX.txt --iterations 30 [--json OUT]

The first form runs the command, attaches `py-spy record --subprocesses --nonblocking -f raw` to it (attached, not launched:
the ROS wheels' interpreter start re-executes itself, which a launched py-spy loses) until it exits and writes
PREFIX.txt (py-spy's raw stacks) and PREFIX.json (the summary); the iterations are the rows of the log.csv the
command names (--out RUN), else --iterations. py-spy counts a thread only while it runs (not while it waits), its
shares are of the time the threads ran or waited for a core. A part's CPU seconds are its share of the CPU time
the command's process tree used (its rusage, the collection workers included), per iteration; the update's
compiled chains (critics, actors) run on two threads at once, so the parts add up to more than the wall time. The
parts are read from the function names of aope_trainer.ppo.update, .train and .data.collector as they are today.
"""

from __future__ import annotations

import resource
import shutil
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.provenance import provenance
from aope_interfaces_py.cli import option, parse_config
from aope_trainer.train.log import read_log

__all__ = ["PARTS", "ProfileConfig", "main", "split_samples"]

_UPDATE = "aope_trainer/ppo/update.py"
_CHAINS = (("_critic_chain", "critic"), ("_actor_chain", "actor"))
"""the Python callers of the compiled chains (py-spy sees no Python frame inside one: gather, forward, backward and
Adam of all its steps)"""
_SETUP = ("__init__", "finish")
"""the chains' set-up (the tensors' numpy views, Adam state) and the step counts after"""


def _has(stack: list[str], function: str, file: str) -> bool:
    return any(frame.startswith(f"{function} (") and file in frame for frame in stack)


def _update_part(stack: list[str]) -> str | None:
    for function, chain in _CHAINS:
        if _has(stack, function, _UPDATE):
            return f"update: {chain} chains (compiled)"
    if any(_has(stack, function, _UPDATE) for function in _SETUP):
        return "update: chain set-up"
    if _has(stack, "prepare", "aope_trainer/ppo/learner.py"):
        return "update: preparation (values, GAE, advantages)"
    if _has(stack, "update", "aope_trainer/ppo/learner.py"):
        return "update: other (plan, diagnostics)"
    return None


def _worker_part(stack: list[str]) -> str:
    if _has(stack, "write_batch", "aope_trainer/data/collector.py") or any("recording/bag_writer.py" in f for f in stack):
        return "bag write (workers)"
    if _has(stack, "act_batch", "aope_agents/learned/policy.py"):
        return "collection: policies (workers)"
    if _has(stack, "simulate_batch", "aope_trainer/data/collector.py"):
        return "collection: simulator (workers)"
    return "collection: worker start and tasks"


_MAIN_PARTS: tuple[tuple[str, Callable[[list[str]], bool]], ...] = (
    ("checkpointing", lambda s: _has(s, "_save", "aope_trainer/train/run.py")
     or _has(s, "snapshot", "aope_trainer/train/learning.py") or _has(s, "save", "aope_trainer/train/learning.py")),
    ("held-out evaluation", lambda s: _has(s, "evaluate", "aope_trainer/train/run.py")),
    ("TensorBoard", lambda s: _has(s, "_scalars", "aope_trainer/train/log.py") or any("tensorboard/" in f for f in s)),
    ("log.csv", lambda s: any("aope_trainer/train/log.py" in frame for frame in s)),
    ("bag read", lambda s: _has(s, "read_dataset", "aope_trainer/data/dataset.py")
     or any("recording/bag_reader.py" in frame or "recording/bag_episodes.py" in frame for frame in s)),
    ("collection: trainer side", lambda s: any("aope_trainer/data/collector.py" in frame for frame in s)),
)

PARTS = (
    "update: critic chains (compiled)", "update: actor chains (compiled)", "update: chain set-up",
    "update: preparation (values, GAE, advantages)",
    "update: other (plan, diagnostics)", "collection: simulator (workers)", "collection: policies (workers)",
    "collection: worker start and tasks", "collection: trainer side", "bag write (workers)", "bag read",
    "checkpointing", "held-out evaluation", "TensorBoard", "log.csv", "startup and imports", "other",
)


_IDLE = "idle pool threads"
"""a thread pool's worker waiting for work, which py-spy counts as running: left out of the shares"""


def _part(stack: list[str]) -> str:
    if stack[-1].startswith("_worker (") and "concurrent/futures/thread.py" in stack[-1]:
        return _IDLE
    processes = sum(frame.startswith("process ") for frame in stack)
    if processes >= 2:  # a child of the trainer: a collection worker
        return _worker_part(stack)
    if any(frame.startswith("_find_and_load (") for frame in stack):
        return "startup and imports"
    update = _update_part(stack)
    if update is not None:
        return update
    return next((name for name, matches in _MAIN_PARTS if matches(stack)), "other")


def split_samples(raw: str) -> Counter[str]:
    """py-spy raw lines (`frame;frame;… count`) counted into PARTS."""
    counts: Counter[str] = Counter()
    for line in raw.splitlines():
        if line.strip():
            stack, count = line.rsplit(" ", 1)
            counts[_part(stack.split(";"))] += int(count)
    return counts


@dataclass(frozen=True)
class ProfileConfig:
    out: str | None = option(None, help="run the command after -- under py-spy; write OUT.txt and OUT.json")
    raw: str | None = option(None, help="summarise this py-spy raw file instead")
    rate: int = option(20, help="py-spy samples per second (more falls behind on two loaded cores)")
    iterations: int | None = option(None, help="iterations the profile covers (default: the rows of the command's"
                                               " --out RUN/log.csv)")
    json: str | None = option(None, help="the summary's JSON file (default with --out: OUT.json)")

    def __post_init__(self) -> None:
        if (self.out is None) == (self.raw is None):
            raise ValueError("give --out PREFIX (and the command after --) or --raw FILE")
        if self.rate < 1:
            raise ValueError(f"--rate must be >= 1, got {self.rate}")


def _record(config: ProfileConfig, command: list[str]) -> tuple[Path, float, float]:
    """Run the command with py-spy attached; the raw file, the command's wall seconds and the CPU seconds of its
    process tree."""
    assert config.out is not None
    spy = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or shutil.which("py-spy")
    if spy is None:
        raise ValueError("py-spy is not installed (bash scripts/setup.sh installs requirements.txt's pin)")
    raw = Path(f"{config.out}.txt")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    process = subprocess.Popen(command)
    try:
        time.sleep(0.3)  # past the interpreter's re-execution
        # --nonblocking: sampled without pausing it (paused at each sample, a run took five times as long)
        subprocess.run([spy, "record", "--subprocesses", "--nonblocking", "-r", str(config.rate), "-f", "raw", "-o",
                        str(raw), "-p", str(process.pid)], check=False, stdout=subprocess.DEVNULL)
    finally:
        process.wait()
    wall = time.perf_counter() - started
    # the command's own children (the workers) were reaped by it, so its rusage holds theirs
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return raw, wall, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def _log_rows(command: list[str]) -> int | None:
    if "--out" not in command:
        return None
    log = Path(command[command.index("--out") + 1]) / "log.csv"
    return len(read_log(log)) if log.exists() else None


def summary(counts: Counter[str], rate: int, iterations: int, cpu_s: float | None) -> dict[str, Any]:
    """Each part's share of the samples and, with the process tree's CPU seconds, its CPU seconds per iteration
    (without them: samples / rate, which counts waiting for a core too)."""
    total = sum(count for name, count in counts.items() if name != _IDLE)
    per_iteration = (cpu_s if cpu_s is not None else total / rate) / iterations
    return {"rate_hz": rate, "iterations": iterations, "samples": total, "idle_samples": counts[_IDLE],
            "cpu_s": cpu_s, "cpu_s_per_iteration": per_iteration,
            "parts": {name: {"cpu_s_per_iteration": per_iteration * counts[name] / total,
                             "share": counts[name] / total} for name in PARTS if counts[name]}}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, command = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    made_by = provenance("aope_trainer.bench.profile_train", argv)  # the code that runs, before anything changes it
    try:
        config = parse_config(ProfileConfig, own, "profile_train", __doc__.split("\n\n")[0])
        if config.out is not None and not command:
            raise ValueError("--out runs a command: give it after --")
        if config.out is not None:
            raw, wall, cpu_s = _record(config, command)
        else:
            raw, wall, cpu_s = Path(str(config.raw)), None, None
        iterations = config.iterations or _log_rows(command)
        if not iterations:
            raise ValueError("give --iterations (the command wrote no log.csv to count them in)")
    except ValueError as error:
        print(f"profile_train: {error}", file=sys.stderr)
        return 2
    result = {**summary(split_samples(raw.read_text(encoding="utf-8")), config.rate, iterations, cpu_s),
              "wall_s": wall, "profiled": command, **made_by}
    print(f"{'part':<48} {'CPU s/iter':>10} {'share':>6}")
    for name, part in result["parts"].items():
        print(f"{name:<48} {part['cpu_s_per_iteration']:>10.3f} {part['share']:>6.1%}")
    print(f"{'total':<48} {result['cpu_s_per_iteration']:>10.3f}  ({iterations} iterations, {result['samples']}"
          f" samples at {config.rate} Hz)")
    target = config.json or (f"{config.out}.json" if config.out else None)
    if target:
        write_json_atomic(target, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())

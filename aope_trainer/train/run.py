"""train.sh: PPO for one framework, iteration by iteration, from episodes recorded as bags.

    python -m aope_trainer.train --framework cdsc --orders LM --preset paper --iterations 5000 --seed 1 \
        --out runs/cdsc-lm-s1 [--lam 0.5] [--workers 2] [--eval-every 25] [--resume]

A new run starts in a new or empty directory with RUN/run.json and RUN/checkpoints/latest at iteration 0 (all that
`--iterations 0` writes). Each iteration: collect the preset's episodes (64 for `paper`) with the current policies —
headless worker processes by default; with `--collect ros` a serving ROS deployment that stays up across iterations
(aope_trainer.data.ros_collection: the agents get each new checkpoint as their `policy` parameter, the recorder
closes one bag per request); or the bag `--from BAG`, or the bags under `--from DIR` (one per iteration, in name
order, recorded with the run's current policies) — write them as a bag, read the bag back
(aope_trainer.data.dataset), update (aope_trainer.ppo), log a row of RUN/log.csv (and TensorBoard, RUN/tb/) and
checkpoint into RUN/checkpoints/: `iter_NNNNNN` every `checkpoint_every` iterations, `best` on a new best and
`latest` (with the resume state: optimisers, schedules, generators) every `--latest-every` iterations and when the
call ends, stops or is refused (a kill -9 loses the iterations since, which a resume trains again). "Best" is the
lowest `eval_makespan_mean_s` with `--eval-every K` (held-out seeds, aope_trainer.train.seeds), else — as the
paper's code — the highest mean return of the collected episodes. Episode seeds follow aope_trainer.train.seeds;
RUN/run.json (aope_trainer.train.record) holds the config, the preset's differences from `paper` and a segment per
start or resume: its iterations, command and code revision. `--resume` continues from RUN/checkpoints/latest with
the same log as an uninterrupted run (timing columns aside); it refuses any setting that changes a logged number
(all but `--workers`, `--ray`, `--collect`, `--keep-bags`, `--latest-every`, `--early-stop` and a higher
`--iterations`), one line per difference. `--early-stop W` ends a run whose best held-out makespan has stopped
improving (aope_trainer.train.early_stop); run.json then says where and why, and a resume with the same W stops at
once. Ctrl-C (exit 130; the workers ignore the SIGINT a terminal sends to the whole process
group) or SIGTERM (exit 143; the way to stop a run started in the background with `nohup … &`, whose SIGINT the
shell ignores) stops a run cleanly, its workers with it: one line with the resume hint. Bad input is refused with
one line and exit 2: before anything is written when it can be seen up front; a new run refused at its first
iteration leaves nothing behind; a later one keeps its finished iterations and gives the resume hint.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from aope_agents.policies.errors import PolicyError
from aope_agents.rollout.episode import run_vec_episodes
from aope_interfaces_py.provenance import command_line
from aope_interfaces_py.agents import AGENT_NAMES
from aope_interfaces_py.allocator import keep_freed_blocks
from aope_interfaces_py.cli import check_output_directory, flag_of, option, parse_config, stop_signals_held
from aope_sim_node.recording.errors import BagError
from aope_sim_node.sim.contract import SEED_LIMIT, SimError
from aope_sim_node.sim.orders import OrderDataError, OrderSet, OrdersConfig
from aope_sim_node.sim.simulator import Dimensions, VecSimulator
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import Dataset, read_dataset
from aope_trainer.data.ray_workers import check_address
from aope_trainer.data.ros_collection import RosCollectionError, RosCollector, RosDeploymentConfig
from aope_trainer.ppo.config import PPOConfig
from aope_trainer.train import learning
from aope_trainer.train.early_stop import Plateau, plateau
from aope_trainer.train.log import LOG_CSV, RunLog, read_log
from aope_trainer.train.record import RUN_JSON, RunRecord, read_record
from aope_trainer.train.seeds import selection_seeds, training_seeds
from aope_trainer.train.stop import exit_code, install_stop_signals

__all__ = ["TrainConfig", "Trainer", "main"]

_COLLECT_SOURCES = ("headless", "ros")
_RESUME_MAY_CHANGE = ("workers", "ray", "collect", "keep_bags", "latest_every", "early_stop")
"""settings a resumed run may change: how its episodes are collected, which bags are kept, how often its resume
state is written and where it may stop early, not which episodes"""
_PER_CALL = ("out", "from_dir", "resume", "no_progress")
"""options of one call, not settings of the run"""


@dataclass(frozen=True, kw_only=True)
class TrainConfig(OrdersConfig):
    """One training run (train.sh)."""

    framework: str = option(help=" | ".join(learning.FRAMEWORKS))
    iterations: int = option(help="train until this iteration (a resumed run continues up to it; 0: a new run's"
                                  " checkpoints/latest only, for --from)")
    out: str = option(help="run directory (log.csv, run.json, checkpoints/, bags/)")
    preset: str = option("paper", help="hyper-parameter preset of aope_trainer.ppo.config")
    seed: int = option(1, help="run seed: network initialisation, shuffles and the training episode seeds")
    lam: float | None = option(None, help="GAE lambda of cdsc (default: the preset's; cdsc-mc is 1, TD(0) is 0)")
    workers: int = option(2, help="collection worker processes")
    lockstep: int = option(32, help="episodes each worker steps together (one forward pass per agent; 32: the "
                                    "paper's 64 episodes are one batch per worker of two)")
    eval_every: int = option(0, help="evaluate every K iterations on held-out seeds (0: never)")
    eval_episodes: int = option(64, help="episodes of each periodic evaluation")
    collect: str = option("headless", help="headless | ros (a serving launch.sh deployment)")
    from_dir: str | None = option(None, flag="--from", help="update from the bag BAG, or from the bag directories under"
                                                           " DIR in name order (recorded with the run's latest)")
    ray: str | None = option(None, help="collection workers as Ray actors: local (a private 127.0.0.1 instance) or ADDRESS")
    keep_bags: bool = option(False, help="keep every iteration's bag (default: only the last)")
    latest_every: int = option(10, help="write checkpoints/latest, the resume state, every K iterations and when the"
                                        " run ends or stops (a kill -9 loses at most the K-1 iterations since)")
    early_stop: int = option(0, help="W: with --eval-every, stop at an evaluation at iteration i >= 2W once the best"
                                     " held-out makespan is less than 0.5 percent below the best by i - W"
                                     " (aope_trainer.train.early_stop; 0: never)")
    resume: bool = option(False, help="continue the run in --out from its latest checkpoint")
    no_progress: bool = option(False, help="no progress bar")

    def __post_init__(self) -> None:
        learning.check_framework(self.framework)
        if self.iterations < 0:
            raise ValueError(f"--iterations must be >= 0, got {self.iterations}")
        if not 0 <= self.seed < SEED_LIMIT:
            raise ValueError(f"--seed must be 0..{SEED_LIMIT - 1}, got {self.seed}")
        if self.lam is not None and not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"--lam must be in [0, 1], got {self.lam}")
        if self.lam is not None and not learning.framework_spec(self.framework).takes_lam:
            raise ValueError(f"--lam applies to cdsc (GAE) only, not to {self.framework}")
        if self.workers < 1 or self.lockstep < 1 or self.latest_every < 1:
            raise ValueError(f"--workers, --lockstep and --latest-every must be >= 1, got {self.workers},"
                             f" {self.lockstep} and {self.latest_every}")
        if self.eval_every < 0:
            raise ValueError(f"--eval-every must be >= 0, got {self.eval_every}")
        if self.early_stop < 0 or (self.early_stop and not self.eval_every):
            raise ValueError(f"--early-stop must be >= 0 and needs --eval-every, got --early-stop {self.early_stop}"
                             f" with --eval-every {self.eval_every}")
        selection_seeds(self.eval_episodes)
        if self.collect not in _COLLECT_SOURCES:
            raise ValueError(f"--collect must be one of {', '.join(_COLLECT_SOURCES)}, got {self.collect!r}")
        if self.from_dir is not None and (self.collect != "headless" or self.ray is not None):
            raise ValueError("--from replaces collection: give it without --collect or --ray")
        if self.ray is not None and self.collect != "headless":
            raise ValueError("--ray runs headless collection workers: give it without --collect ros")
        if self.ray is not None:
            check_address(self.ray)

    @property
    def run_dir(self) -> Path:
        return Path(self.out)


class Trainer:
    """The state of one run between iterations: the learner, the checkpoints, the log, the best so far."""

    def __init__(self, config: TrainConfig, orders: OrderSet, command: str) -> None:
        self.config = config
        self.orders = orders
        self.dims = Dimensions(orders)
        self.ppo = learning.ppo_config(config.framework, config.preset, config.lam)
        self.learner = learning.new_learner(config.framework, self.dims, self.ppo, config.seed)
        self.checkpoints = learning.RunCheckpointer(config.run_dir, config.framework, orders, self.ppo, config.seed)
        self.command = command
        self.first_iteration = 1
        self.best: float | None = None
        self.finished = 0
        """iterations this call has finished"""
        self.log: RunLog | None = None
        self._collector: Collector | None = None
        self._ros: RosCollector | None = None
        self._new_directory: bool | None = None
        """a new run, once opened: whether it made its directory (else the directory was empty)"""
        self.record: RunRecord | None = None
        self._unsaved: learning.Snapshot | None = None
        """the last finished iteration's state while checkpoints/latest is older"""
        self.evaluations: dict[int, float] = {}
        """iteration → held-out makespan of every evaluation of the run so far"""
        self.plateau: Plateau | None = None
        """set when --early-stop ends the run at its last finished iteration"""
        self._period_start: float | None = None
        """where the current iteration's wall time (iter_s) began: the previous row, or this call's first iteration"""
        self._recorded: dict[str, Any] | None = None
        if config.resume:
            self._recorded = read_record(config.run_dir)
            differences = _resume_differences(self._recorded, config, self.ppo)
            if differences:
                raise ValueError("\n".join(differences))
            resumed = self.checkpoints.resume(self.learner)
            self.first_iteration, self.best = resumed.iteration + 1, resumed.best
            log = config.run_dir / LOG_CSV  # none yet after `--iterations 0`
            self.evaluations = {int(row["iteration"]): float(row["eval_makespan_mean_s"])
                                for row in (read_log(log) if log.is_file() else [])
                                if row["eval_makespan_mean_s"] and int(row["iteration"]) <= resumed.iteration}
        else:
            _check_new_run_directory(config.run_dir)

    @property
    def stopped_early_at(self) -> int | None:
        """The iteration an earlier --early-stop with this call's W ended this (resumed) run at, if one did."""
        stop = (self._recorded or {}).get("early_stop", {})
        return stop["iteration"] if stop.get("window") == self.config.early_stop else None

    @property
    def opened(self) -> bool:
        return self.log is not None

    def open(self) -> None:
        """Write what the run starts with: a new run its directory, checkpoints/latest at iteration 0 and run.json
        (so that it resumes from any stop); a resumed run its run.json, with this call added as a segment."""
        config = self.config
        revision = self.checkpoints.revision
        keep_freed_blocks()  # process-wide: every iteration reallocates the last one's arrays (allocator.py)
        with stop_signals_held():
            if self._recorded is None:
                self._new_directory = not config.run_dir.exists()
                config.run_dir.mkdir(parents=True, exist_ok=True)
                self.checkpoints.save(self.checkpoints.snapshot(self.learner, 0, best=None), periodic=False,
                                      is_best=False, latest=True)
                self.record = RunRecord.new(config.run_dir, {
                    "config": asdict(config), "ppo": asdict(self.ppo),
                    "preset_differences": learning.preset_differences(config.preset),
                    "orders": self.orders.name, "orders_id": self.orders.id(), "t_ofs": self.orders.t_ofs,
                    "seed_rule": "aope_trainer.train.seeds: 200001 + counter_hash(S, i, j, 0x7EA1) mod (2^32 - 200001)",
                }, self.command, revision)
            else:
                changed = {name: getattr(config, name) for name in (*_RESUME_MAY_CHANGE, "iterations")}
                self.record = RunRecord.resumed(config.run_dir, self._recorded, changed, self.first_iteration - 1,
                                                self.command, revision)
            self.record.write()
            self.log = RunLog(config.run_dir)
            self.log.keep_until(self.first_iteration - 1)

    def discard_if_unused(self) -> bool:
        """After a refusal: remove a new run that finished no iteration (its directory was new or empty, so this
        leaves nothing behind); True if it did."""
        if self._new_directory is None or self.finished:
            return False
        self.close()
        if self._new_directory:
            shutil.rmtree(self.config.run_dir)
        else:
            for entry in self.config.run_dir.iterdir():
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        return True

    def __enter__(self) -> Trainer:
        if not self.opened:
            self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Write checkpoints/latest if it is behind the last finished iteration (at the end, a stop or a refusal),
        then close the log and the collection."""
        try:
            if self._unsaved is not None:
                with stop_signals_held():
                    self._save(self._unsaved, periodic=False, is_best=False, latest=True)
        finally:
            if self.log is not None:
                self.log.close()
            if self._collector is not None:
                self._collector.close()
                self._collector = None
            if self._ros is not None:
                self._ros.close()
                self._ros = None

    def collect_and_update(self, iteration: int) -> tuple[Path, dict[str, Any]]:
        """One iteration from headless or ROS collection; returns the iteration's bag and its log row."""
        self._begin_iteration()
        config = self.config
        bag = config.run_dir / "bags" / f"iter_{iteration:06d}"
        if bag.exists():  # left by an interrupted iteration: it is collected again, identically
            shutil.rmtree(bag)
        seeds = training_seeds(config.seed, iteration, self.ppo.episodes_per_iteration)
        if config.collect == "ros":
            return bag, self._update(iteration, bag, {"collect_s": self._collect_ros(iteration, seeds, bag),
                                                      "write_s": 0.0}, check_policies=True)
        if self._collector is None:
            self._collector = Collector(CollectorConfig(orders=config.orders, locations=config.locations,
                                                        t_ofs=config.t_ofs, workers=config.workers,
                                                        lockstep=config.lockstep, run=config.seed,
                                                        ray=config.ray))
        started = time.perf_counter()
        result = self._collector.collect(self.acting_policy(), seeds, bag)
        wall = time.perf_counter() - started
        # the workers' own split of their time, applied to the wall time of the whole collection
        share = result.write_s / max(result.simulate_s + result.write_s, 1e-9)
        timings = {"collect_s": wall * (1 - share), "write_s": wall * share}
        return bag, self._update(iteration, bag, timings, check_policies=False)

    def _collect_ros(self, iteration: int, seeds: list[int], bag: Path) -> float:
        """The iteration's episodes from the serving deployment (started at the first); its wall seconds (the
        recorder writes while the episodes run: no write time of its own)."""
        config = self.config
        if self._ros is None:
            self._ros = RosCollector(RosDeploymentConfig(orders=config.orders, locations=config.locations,
                                                         t_ofs=config.t_ofs, directory=config.run_dir / "ros"))
        acting = self._ros.acting_dir(iteration)
        self.checkpoints.save_acting(self.learner, iteration - 1, acting)
        return self._ros.collect(acting, self.acting_policy(), seeds, bag, request_id=iteration)

    def update_from(self, iteration: int, bag: Path) -> dict[str, Any]:
        """One iteration from a bag recorded elsewhere (--from): refused unless recorded with the current policies."""
        self._begin_iteration()
        return self._update(iteration, bag, {}, check_policies=True)

    def _begin_iteration(self) -> None:
        if self._period_start is None:
            self._period_start = time.perf_counter()

    def _update(self, iteration: int, bag: Path, timings: dict[str, float], check_policies: bool) -> dict[str, Any]:
        started = time.perf_counter()
        data = read_dataset(bag)
        timings["read_s"] = time.perf_counter() - started
        if check_policies:
            learning.check_on_policy(data, self.acting_policy())
        return self.finish_iteration(iteration, data, timings)

    def acting_policy(self) -> learning.JointPolicy:
        return learning.acting_policy(self.learner, self.config.framework, self.orders)

    def iteration_row(self, iteration: int, data: Dataset, diagnostics: dict[str, float],
                      timings: dict[str, float]) -> dict[str, Any]:
        makespans = np.array([episode.makespan_s for episode in data.episodes])
        returns = np.array([episode.terminal_reward for episode in data.episodes])
        return {
            **diagnostics, "iteration": iteration, "episodes": len(data.episodes), "transitions": data.n_transitions,
            "makespan_mean_s": float(makespans.mean()), "makespan_std_s": float(makespans.std()),
            "return_mean": float(returns.mean()), **self.learner_rates(), **timings,
        }

    def learner_rates(self) -> dict[str, float]:
        """The learning rates of the update just made (its index is learner.iteration − 1)."""
        factor = self.ppo.lr_factor(self.learner.iteration - 1)
        return {"lr_actor": self.ppo.lr_actor * factor, "lr_critic": self.ppo.lr_critic * factor}

    def evaluate(self) -> float:
        """Mean makespan of the current (updated) policies on the held-out selection seeds."""
        seeds = selection_seeds(self.config.eval_episodes)
        policy = self.acting_policy()
        width = min(len(seeds), 64)
        vec = VecSimulator(self.orders, width)
        ends = []
        for begin in range(0, len(seeds), width):
            chunk = seeds[begin : begin + width]
            if len(chunk) != vec.n:
                vec = VecSimulator(self.orders, len(chunk))
            ends += run_vec_episodes(vec, policy, chunk)
        return float(np.mean([end.makespan_s for end in ends]))

    def finish_iteration(self, iteration: int, data: Dataset, timings: dict[str, float]) -> dict[str, Any]:
        started = time.perf_counter()
        diagnostics = self.learner.update(data)
        timings["update_s"] = time.perf_counter() - started
        eval_makespan = None
        if self.config.eval_every and iteration % self.config.eval_every == 0:
            started = time.perf_counter()
            eval_makespan = self.evaluate()
            timings["eval_s"] = time.perf_counter() - started
        row = self.iteration_row(iteration, data, diagnostics, timings)
        row["eval_makespan_mean_s"] = eval_makespan
        improved = self._improves(row)
        if eval_makespan is not None:
            self.evaluations[iteration] = eval_makespan
            if self.config.early_stop:
                self.plateau = plateau(self.evaluations, iteration, self.config.early_stop)
        snapshot = self.checkpoints.snapshot(self.learner, iteration, self.best)
        assert self.log is not None and self._period_start is not None, \
            "a Trainer is opened (open() or `with`) before its first iteration"
        # the whole loop since the previous row: the previous iteration's log writes and checkpoints count here
        now = time.perf_counter()
        row["iter_s"], self._period_start = now - self._period_start, now
        with stop_signals_held():  # the row and the checkpoints of an iteration, or none of them
            self.log.write(row)
            # an early stop's latest is the stop's iteration before run.json says so: a resume never finds the
            # stop recorded with an older latest
            self._save(snapshot, periodic=iteration % self.ppo.checkpoint_every == 0, is_best=improved,
                       latest=iteration % self.config.latest_every == 0 or self.plateau is not None)
            self.finished += 1
            if self.plateau is not None:
                self.record.stopped_early(asdict(self.plateau))
        return row

    def _save(self, snapshot: learning.Snapshot, periodic: bool, is_best: bool, latest: bool) -> None:
        """An iteration's checkpoints; with `latest`, first the log's rows up to it to disk and after it run.json's
        segment (a kill before latest's next write loses the iterations since: the resume trains them again)."""
        assert self.log is not None and self.record is not None
        if latest:
            self.log.sync()
        self.checkpoints.save(snapshot, periodic=periodic, is_best=is_best, latest=latest)
        self._unsaved = None if latest else snapshot
        if latest:
            self.record.trained_until(snapshot.iteration)

    def _improves(self, row: dict[str, Any]) -> bool:
        """Lower held-out makespan with --eval-every (only at evaluations), else higher mean return."""
        if self.config.eval_every:
            score = row["eval_makespan_mean_s"]
            if score is None:
                return False
            better = self.best is None or score < self.best
        else:
            score = row["return_mean"]
            better = self.best is None or score > self.best
        if better:
            self.best = score
        return better


def _shown(value: object) -> str:
    return "none" if value is None else str(value)


def _resume_differences(recorded: dict[str, Any], config: TrainConfig, ppo: PPOConfig) -> list[str]:
    """The run's recorded settings that the command changes, one line each (none: it may resume)."""
    ran = recorded["config"]
    lines = []
    for spec in fields(TrainConfig):
        name = spec.name
        if name in _RESUME_MAY_CHANGE or name in _PER_CALL or name not in ran:
            continue
        # --lam's none is the preset's λ: compare the λ each one trains with
        before, now = (recorded["ppo"]["lam"], ppo.lam) if name == "lam" else (ran[name], getattr(config, name))
        if name == "iterations":
            if now < before:
                lines.append(f"--resume: --iterations {now} is below the run's {before} (it may only go up)")
        elif before != now:
            lines.append(f"--resume: {flag_of(spec)} {_shown(now)} differs from the run's {_shown(before)} (a"
                         f" resume may change only --workers, --ray, --collect, --keep-bags, --latest-every,"
                         f" --early-stop and --iterations, up)")
    if not lines:  # the same flags: the code's preset may still have changed since
        ran_ppo = recorded["ppo"]
        lines += [f"--resume: --preset {config.preset} now sets {name} {value}, the run's was {ran_ppo[name]}"
                  for name, value in asdict(ppo).items() if name in ran_ppo and ran_ppo[name] != value]
    return lines


def _check_new_run_directory(run_dir: Path) -> None:
    """A new run goes into a new or empty directory (checked before anything is written)."""
    if any((run_dir / name).exists() for name in (RUN_JSON, "log.csv", "checkpoints")):
        raise ValueError(f"--out {run_dir}: holds a run already (continue it with --resume, or choose another"
                         f" directory)")
    try:
        check_output_directory("--out", str(run_dir), new=True)
    except ValueError:
        raise ValueError(f"--out {run_dir}: neither a new or empty directory nor a run (a new run needs one"
                         f" of its own)") from None


def _bag_sources(from_dir: str | None) -> list[Path] | None:
    """--from's bags, in the order they are used: BAG itself (a directory of .mcap files), else the directories
    under DIR by name."""
    if from_dir is None:
        return None
    source = Path(from_dir)
    if not source.is_dir():
        raise ValueError(f"--from {source}: not a directory")
    if any(source.glob("*.mcap")):
        return [source]
    dirs = sorted(path for path in source.iterdir() if path.is_dir())
    if not dirs:
        raise ValueError(f"--from {source}: neither a bag nor a directory of bags")
    return dirs


def _train(config: TrainConfig, trainer: Trainer, sources: list[Path] | None) -> None:
    last = config.iterations
    if sources is not None:
        last = min(last, trainer.first_iteration - 1 + len(sources))
    bar = tqdm(total=last, initial=trainer.first_iteration - 1, desc=f"train {config.framework}", unit="it",
               disable=config.no_progress, smoothing=0.1)
    with bar, trainer:
        previous: Path | None = None
        for iteration in range(trainer.first_iteration, last + 1):
            if sources is None:
                bag, row = trainer.collect_and_update(iteration)
                if previous is not None and not config.keep_bags:
                    shutil.rmtree(previous, ignore_errors=True)
                previous = bag
            else:
                row = trainer.update_from(iteration, sources[iteration - trainer.first_iteration])
            evaluated = row["eval_makespan_mean_s"]
            bar.set_postfix_str(f"makespan {row['makespan_mean_s']:.0f} s"
                                + (f", eval {evaluated:.0f} s" if evaluated is not None else ""))
            bar.update(1)
            if trainer.plateau is not None:
                break
    if trainer.plateau is not None:
        print(f"train: {trainer.plateau.describe()}")


def _resume_hint(config: TrainConfig) -> str:
    return f"continue with --resume --out {config.run_dir}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    install_stop_signals()  # again, for a caller of main() that did not
    config: TrainConfig | None = None
    trainer: Trainer | None = None
    try:
        config = parse_config(TrainConfig, argv, "train.sh", __doc__.split("\n\n")[0])
        sources = _bag_sources(config.from_dir)
        trainer = Trainer(config, config.load_orders(), command_line("aope_trainer.train", argv))
        if config.resume and trainer.first_iteration > config.iterations:
            print(f"train: {config.run_dir} is at iteration {trainer.first_iteration - 1} already"
                  f" (--iterations {config.iterations})")
            return 0
        if config.resume and trainer.stopped_early_at is not None:
            print(f"train: {config.run_dir} stopped early at iteration {trainer.stopped_early_at} already (resume"
                  f" without --early-stop, or with another W, to train on)")
            return 0
        _train(config, trainer, sources)
    except (BagError, OrderDataError, PolicyError, SimError, ValueError) as error:
        lines = str(error).splitlines()
        if config is not None and trainer is not None and trainer.opened and not trainer.discard_if_unused():
            lines[-1] += f"; {_resume_hint(config)}"
        print("\n".join(f"train: {line}" for line in lines), file=sys.stderr)
        return 2
    except RosCollectionError as error:
        assert config is not None
        print(f"train: --collect ros: {error}; {_resume_hint(config)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as stop:
        hint = _resume_hint(config) if config is not None and trainer is not None and trainer.opened else None
        print(f"train: interrupted; {hint or 'nothing written'}", file=sys.stderr)
        return exit_code(stop)
    print(f"train: {config.run_dir}: {', '.join(AGENT_NAMES)} checkpoints in {config.run_dir / 'checkpoints'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

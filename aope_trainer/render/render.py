"""Pictures of an episode: an animation drawn like the paper's Fig. 1 and a Gantt chart of every unit's status.

    python -m aope_trainer.render.render BAG [--episode I] [--out DIR] [--fps F] [--speed X] [--format mp4|gif]
    python -m aope_trainer.render.render --orders LM --seed 1 --policy cdsc [--out DIR ...]
    python -m aope_trainer.render.render --compare SPEC_A,SPEC_B --orders LM --seed S [--out DIR]

From a bag (a ROS recording or a headless collection; I is the i of `episode i/N`, default 1) the episode is
re-simulated from the order data, seed and applied actions the bag holds, each decision checked against the
recorded one: a bag that does not give its own episode is refused, naming the first decision that differs. Without
a bag, --policy runs the episode headless. Writes DIR/episode_<seed>.mp4 (or .gif; at most 3 MB) and
DIR/gantt_<seed>.png; --compare writes DIR/compare_<seed>.png (the two Gantt charts on one time axis and each
unit's time per status). A frame shows the state at the last decision at or before its time (the simulator
reports its state at decisions); frames are `speed` sim seconds per wall second apart at `fps`.
"""

from __future__ import annotations

import bisect
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import imageio_ffmpeg
import numpy as np
from tqdm import tqdm

from aope_agents.policies.errors import PolicyError
from aope_agents.policies.registry import resolve
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.agents import TICKS_PER_S, tick_to_s
from aope_interfaces_py.cli import check_output_directory, command_main, option
from aope_sim_node.recording.errors import BagError
from aope_sim_node.sim.contract import SimError, episode_seeds
from aope_sim_node.sim.orders import OrderDataError, OrderSet, OrdersConfig
from aope_sim_node.viz.frame import FrameModel, frame_model
from aope_trainer.render.gantt import plot_comparison, plot_gantt, status_intervals
from aope_trainer.render.replay import (
    ReplayMismatchError,
    SimulatedEpisode,
    replay_inputs,
    simulate_policy,
    simulate_recorded,
)
from aope_trainer.render.scene import HEIGHT, WIDTH, draw

__all__ = ["MAX_ANIMATION_BYTES", "RenderConfig", "frame_models", "main", "write_animation"]

MAX_ANIMATION_BYTES = 3 << 20
FORMATS = ("mp4", "gif")


@dataclass(frozen=True, kw_only=True)
class RenderConfig(OrdersConfig):
    bag: str | None = option(None, help="bag directory or .mcap file to render (also the first argument)")
    episode: int = option(1, help="the i of `episode i/N` of the bag's episode to render")
    salvage: bool = option(False, help="a bag cut short: render one of the episodes that ended before the damage")
    seed: int | None = option(None, help="episode seed without a bag (with --policy or --compare)")
    policy: str | None = option(None, help="policy spec of a headless episode (aope_agents.policies.registry)")
    compare: str | None = option(None, help="SPEC_A,SPEC_B: their Gantt charts and time per status, one figure")
    out: str = option("runs/render", help="output directory")
    fps: float = option(10.0, help="frames per wall second of the animation")
    speed: float = option(100.0, help="sim seconds per wall second of the animation")
    format: str = option("mp4", help="animation format: mp4 | gif")
    no_progress: bool = option(False, help="no progress bar")

    def __post_init__(self) -> None:
        modes = [name for name, value in (("BAG", self.bag), ("--policy", self.policy), ("--compare", self.compare))
                 if value is not None]
        if len(modes) != 1:
            raise ValueError("give one of BAG, --policy SPEC or --compare SPEC_A,SPEC_B"
                             + (f", not {' and '.join(modes)}" if modes else ""))
        if self.bag is not None:
            if self.seed is not None:
                raise ValueError(f"--seed {self.seed}: a bag's episode has its own seed (choose it with --episode)")
            if not Path(self.bag).exists():
                raise ValueError(f"BAG {self.bag}: no such file or directory")
            if self.episode < 1:
                raise ValueError(f"--episode must be >= 1, got {self.episode}")
        elif self.seed is None:
            raise ValueError(f"{modes[0]} needs --seed S")
        else:
            episode_seeds(self.seed, 1)
        if self.compare is not None and len(self.compare_specs) != 2:
            raise ValueError(f"--compare {self.compare}: expected two policy specs SPEC_A,SPEC_B")
        for name in ("fps", "speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--{name} must be > 0, got {getattr(self, name)}")
        if self.format not in FORMATS:
            raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        check_output_directory("--out", self.out)

    @property
    def compare_specs(self) -> list[str]:
        """SPEC_A,SPEC_B split at the commas; a part `agent=SPEC` joins the part before it when that is one too,
        so a per-agent spec (`default=cdsc,pc=F3`) stays whole."""
        parts = self.compare.split(",") if self.compare else []
        specs: list[str] = []
        for part in parts:
            if specs and "=" in part and "=" in specs[-1]:
                specs[-1] += "," + part
            else:
                specs.append(part)
        return specs


def frame_ticks(t_end: int, fps: float, speed: float) -> list[int]:
    """The ticks the frames show: every speed/fps sim seconds from 0, and T_end last."""
    step = speed * TICKS_PER_S / fps
    ticks = [round(i * step) for i in range(int(t_end / step) + 1)]
    return ticks if ticks[-1] == t_end else [*ticks, t_end]


def frame_models(episode: SimulatedEpisode, orders: OrderSet, fps: float, speed: float) -> Iterator[FrameModel]:
    """Each frame's model: the last snapshot taken at or before the frame's tick."""
    snapshot_ticks = [snapshot["t"] for snapshot in episode.snapshots]
    for tick in frame_ticks(episode.t_end, fps, speed):
        index = bisect.bisect_right(snapshot_ticks, tick) - 1
        yield frame_model(episode.snapshots[index], orders, episode.labels[index])


def write_animation(models: Iterator[FrameModel], n_frames: int, path: Path, fps: float, progress: bool,
                    comment: str = "") -> int:
    """Draw and encode the frames with imageio-ffmpeg's ffmpeg (H.264 for .mp4; .gif through a palette of the
    frames' own colours, only the changed pixels per frame), `comment` in the file's comment; returns the file's
    size."""
    gif = path.suffix == ".gif"
    writer = imageio_ffmpeg.write_frames(
        str(path), (WIDTH, HEIGHT), fps=fps, codec="gif" if gif else "libx264",
        pix_fmt_out="pal8" if gif else "yuv420p", quality=None if gif else 5, macro_block_size=8,
        output_params=["-vf", "split[a][b];[a]palettegen=stats_mode=full:reserve_transparent=1[p];"
                              "[b][p]paletteuse=dither=none:diff_mode=rectangle"] if gif
        else ["-preset", "fast", "-metadata", f"comment={comment}"],
        ffmpeg_log_level="error")
    writer.send(None)
    for model in tqdm(models, total=n_frames, desc=path.name, unit="frame", disable=not progress, mininterval=0.5):
        writer.send(np.asarray(draw(model).convert("RGB")))
    writer.close()
    if gif and comment:
        _add_gif_comment(path, comment)
    return path.stat().st_size


def _add_gif_comment(path: Path, comment: str) -> None:
    """A GIF comment extension before the trailer (ffmpeg's GIF muxer writes no metadata)."""
    data = path.read_bytes()
    if not data.endswith(b"\x3b"):
        raise ValueError(f"{path}: not a complete GIF file")
    text = comment.encode()
    blocks = b"".join(bytes([len(part)]) + part for part in (text[i : i + 255] for i in range(0, len(text), 255)))
    path.write_bytes(data[:-1] + b"\x21\xfe" + blocks + b"\x00\x3b")


def _render_episode(config: RenderConfig, orders: OrderSet, episode: SimulatedEpisode, title: str, out: Path,
                    description: str) -> None:
    animation = out / f"episode_{episode.seed}.{config.format}"
    gantt = out / f"gantt_{episode.seed}.png"
    n_frames = len(frame_ticks(episode.t_end, config.fps, config.speed))
    size = write_animation(frame_models(episode, orders, config.fps, config.speed), n_frames, animation,
                           config.fps, not config.no_progress, description)
    plot_gantt(status_intervals(episode.events, episode.t_end), title, gantt, description)
    print(f"{animation}: {n_frames} frames, {size / 1e6:.2f} MB; {gantt}")
    if size > MAX_ANIMATION_BYTES:
        raise ValueError(f"{animation}: {size / 1e6:.2f} MB, more than {MAX_ANIMATION_BYTES / 1e6:.2f} MB: "
                         f"lower --fps or raise --speed")


def _outputs(config: RenderConfig, out: Path, seed: int | None) -> list[Path]:
    if config.compare is not None:
        return [out / f"compare_{seed}.png"]
    return [out / f"episode_{seed}.{config.format}", out / f"gantt_{seed}.png"]


def _run(config: RenderConfig, argv: list[str]) -> int:
    made_by = provenance("aope_trainer.render.render", argv)
    description = f"{made_by['command']} (code revision {made_by['code_revision']})"
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if config.bag is not None:
        orders, episodes = replay_inputs(config.bag, salvage=config.salvage)
        chosen = [episode for episode in episodes if episode.number == config.episode]
        if not chosen:
            count = episodes[0].count if episodes else 0
            raise ValueError(f"--episode {config.episode}: {config.bag} holds {count} episodes, complete: "
                             f"{', '.join(str(episode.number) for episode in episodes) or 'none'}")
        [recorded] = chosen
        for path in _outputs(config, out, recorded.seed):
            check_results_file("--out", str(path))
        try:
            episode = simulate_recorded(orders, recorded)
        except ReplayMismatchError as error:
            raise ReplayMismatchError(f"{config.bag}: {error}") from None
        _render_episode(config, orders, episode, f"{Path(config.bag).name}, {recorded.name} ({orders.name})", out,
                        description)
        return 0
    for path in _outputs(config, out, config.seed):
        check_results_file("--out", str(path))
    orders = config.load_orders()
    if config.policy is not None:
        policy = resolve(config.policy, orders)
        episode = simulate_policy(orders, policy, config.seed)
        _render_episode(config, orders, episode, f"{config.policy} on {orders.name}, seed {config.seed}", out,
                        description)
        return 0
    policies = [(spec, resolve(spec, orders)) for spec in config.compare_specs]  # both checked before either runs
    runs = []
    for spec, policy in policies:
        episode = simulate_policy(orders, policy, config.seed)
        runs.append((spec, status_intervals(episode.events, episode.t_end)))
    path = out / f"compare_{config.seed}.png"
    plot_comparison(runs, f"{orders.name}, seed {config.seed}: where the time goes", path, description)
    print(f"{path}: " + ", ".join(f"{spec} T_end {tick_to_s(intervals.t_end):.1f} s" for spec, intervals in runs))
    return 0


_main = command_main(RenderConfig, "render", __doc__, _run,
                     errors=(BagError, OrderDataError, PolicyError, ReplayMismatchError, SimError, ValueError,
                             OSError))


def main(argv: list[str] | None = None) -> int:
    """A first argument that is not an option is the bag (render.sh BAG ...)."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    if arguments and not arguments[0].startswith("-"):
        arguments = ["--bag", *arguments]
    return _main(arguments)


if __name__ == "__main__":
    raise SystemExit(main())

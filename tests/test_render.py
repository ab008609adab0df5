"""render.sh: an episode re-simulated from a bag (checked decision by decision) or run headless, drawn as frames
whose drawn model is the snapshot at their tick, and its Gantt chart of the status events."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from aope_agents.policies.registry import resolve
from aope_agents.rollout.episode import run_episode
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.domain import claim_domain_id
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.replay_data import (
    LOCATIONS_ATTACHMENT,
    ORDERS_ATTACHMENT,
    REPLAY_METADATA,
    replay_metadata,
)
from aope_sim_node.recording.bag_reader import read_bag
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.errors import BagError
from aope_interfaces_py.wire_layout import parse_layout
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_trainer.data.collector import Collector, CollectorConfig, bag_topics
from aope_sim_node.viz.units import UNITS, WORKING
from aope_trainer.render.gantt import status_intervals
from aope_trainer.render.render import frame_models, frame_ticks, main
from aope_trainer.render.replay import ReplayMismatchError, replay_inputs, simulate_policy, simulate_recorded
from aope_trainer.render.scene import HEIGHT, WIDTH, draw

ROOT = Path(__file__).resolve().parents[1]
SEEDS = [3, 4]


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("render") / "bag"
    with Collector(CollectorConfig(orders="LM", lockstep=2)) as collector:
        collector.collect(resolve("random:2"), SEEDS, out)
    return out


def _snapshots_by_tick(orders, seed: int, actions: np.ndarray) -> dict[int, dict]:
    """An independent replay of the actions: the last snapshot at each decision tick, and the end's."""
    sim = Simulator(orders)
    request = sim.reset(seed)
    by_tick = {}
    for action in actions.tolist():
        by_tick[sim.snapshot()["t"]] = sim.snapshot()
        request = sim.step(action)
    by_tick[sim.snapshot()["t"]] = sim.snapshot()
    assert not hasattr(request, "mask")  # the actions end the episode
    return by_tick


def test_each_frame_draws_the_snapshot_at_its_tick(bag: Path) -> None:
    orders, episodes = replay_inputs(bag)
    assert [(e.number, e.count, e.seed) for e in episodes] == [(1, 2, 3), (2, 2, 4)]
    recorded = episodes[1]
    episode = simulate_recorded(orders, recorded)
    by_tick = _snapshots_by_tick(orders, recorded.seed, recorded.action)
    snapshot_ticks = sorted(by_tick)
    models = list(frame_models(episode, orders, fps=1, speed=100))
    frames = frame_ticks(episode.t_end, 1, 100)
    assert len(models) == len(frames) and frames[-1] == episode.t_end == recorded.t_end
    seen_items = seen_carousel = 0
    for frame_tick, model in zip(frames, models):
        # the state at the last decision at or before the frame's time
        assert model.tick == max(t for t in snapshot_ticks if t <= frame_tick)
        snapshot = by_tick[model.tick]
        assert model.items_per_conveyor == tuple(len(c["items"]) for c in snapshot["conveyors"])
        assert model.carousel_occupancy == sum(slot >= 0 for slot in snapshot["carousel"])
        for box, fill in zip(snapshot["boxes"], model.boxes, strict=True):
            pieces = sum(count for _, count in orders.need[box["ship"]])
            assert (fill.ship, fill.pieces) == (box["ship"], pieces)
            assert fill.sorted_pieces == pieces - sum(count for _, count in box["unsorted"])
        assert model.policies == ("random:2",) * 4
        seen_items += sum(model.items_per_conveyor)
        seen_carousel += model.carousel_occupancy
    assert seen_items and seen_carousel
    assert models[-1].orders_left == 0 and models[-1].orders_done == orders.n_ship
    assert models[0].orders_done == 0
    first, middle = draw(models[0]), draw(models[len(models) // 2])
    assert first.size == (WIDTH, HEIGHT) and first.tobytes() != middle.tobytes()


def test_a_policy_label_changes_at_the_decision_its_policy_changes(bag: Path) -> None:
    orders, [recorded, _] = replay_inputs(bag)
    k = int(np.flatnonzero(recorded.agent == AgentId.PC)[5])
    policy = recorded.policy.copy()
    policy[k:][recorded.agent[k:] == AgentId.PC] = "swapped"
    episode = simulate_recorded(orders, type(recorded)(**{**vars(recorded), "policy": policy}))
    pc_labels = [labels[AgentId.PC] for labels in episode.labels]
    assert pc_labels[:k] == ["random:2"] * k and set(pc_labels[k:]) == {"swapped"}


def test_gantt_intervals_add_up_to_t_end_and_give_the_events_utilisation() -> None:
    orders = load_orders("LM")
    episode = simulate_policy(orders, resolve("F3-P7-R4-S2", orders), 10001)
    intervals = status_intervals(episode.events, episode.t_end)
    for unit in UNITS:
        lane = intervals.lanes[unit]
        assert lane[0][0] == 0 and lane[-1][1] == episode.t_end
        assert all(a[1] == b[0] for a, b in zip(lane, lane[1:]))
        assert sum(end - start for start, end, _ in lane) == episode.t_end
        # the utilisation straight from the events: working from each 'working' event to the unit's next event
        changes = [(tick, status) for tick, process, index, status, _ in episode.events if (process, index) == unit]
        ends = [tick for tick, _ in changes[1:]] + [episode.t_end]
        working = sum(end - tick for (tick, status), end in zip(changes, ends) if status == "working")
        assert intervals.time_in(unit, WORKING) == working
        assert intervals.utilisation(unit) == pytest.approx(working / episode.t_end)
        assert 0 < intervals.utilisation(unit) < 1
    end = run_episode(Simulator(orders), resolve("F3-P7-R4-S2", orders), 10001)
    assert end.t_end == episode.t_end  # the same episode evaluate.sh runs


def _copy_bag(bag: Path, out: Path, edit_applied=None, replay_data=None) -> None:
    """A copy of the bag written by our writer: each block of applied decisions through `edit_applied(payloads)`
    (in place), the order data and replay metadata replaced by `replay_data` ((attachments, metadata record))."""
    applied_topic = Topics("").applied
    out.mkdir()
    for file in read_bag(bag):
        with BagFileWriter(out / file.path.name) as writer:
            channels = {spec.name: writer.add_topic(spec) for spec in bag_topics(Topics(""))}
            for channel_id, channel in file.channels.items():
                for block in file.blocks.get(channel_id, []):
                    payloads = block.payloads.copy()
                    if channel.topic == applied_topic and edit_applied is not None:
                        edit_applied(payloads)
                    writer.write_block(channels[channel.topic], block.log_times, block.log_times, payloads)
            attachments, metadata = replay_data or (file.attachments, file.metadata[REPLAY_METADATA])
            for name, data in attachments.items():
                writer.attach(name, "text/csv", data)
            for name, values in file.metadata.items():
                writer.add_metadata(name, metadata if name == REPLAY_METADATA else values)


def _altered_copy(bag: Path, out: Path) -> tuple[int, int, int]:
    """A copy of the bag in which the first episode's applied action of one PC decision with a choice is another
    valid action: (k, recorded action, new action)."""
    record = read_episodes(bag).episodes[0]
    requests = record.requests[AgentId.PC]
    row = int(np.flatnonzero(requests.mask.sum(axis=1) > 1)[3])
    k = int(requests.k[row])
    old = int(record.applied.action[k])
    new = int(next(a for a in np.flatnonzero(requests.mask[row]) if a != old))

    def alter(payloads: np.ndarray) -> None:
        layout = parse_layout(payloads[0])
        values = {label: payloads[:, layout.value_offset(label): layout.value_offset(label) + 8].copy()
                  .view("<f8")[:, 0] for label in ("seed", "k")}
        offset = layout.value_offset("action")
        for i in np.flatnonzero((values["seed"] == record.seed) & (values["k"] == k)):
            payloads[i, offset: offset + 8] = np.frombuffer(np.float64(new).tobytes(), np.uint8)

    _copy_bag(bag, out, edit_applied=alter)
    return k, old, new


def test_episodes_of_other_order_data_than_the_attached_are_refused(bag: Path, tmp_path: Path) -> None:
    hm = load_orders("HM")
    attachments = {ORDERS_ATTACHMENT: hm.csv_text().encode(), LOCATIONS_ATTACHMENT: hm.locations_text().encode()}
    _copy_bag(bag, tmp_path / "other", replay_data=(attachments, replay_metadata(hm, {})))
    with pytest.raises(BagError, match=r"episode 1/2 seed 3 ran on orders LM .* the bag's order data is HM"):
        replay_inputs(tmp_path / "other")


def test_a_bag_whose_action_was_altered_is_refused_naming_the_decision(bag: Path, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    k, _, new = _altered_copy(bag, tmp_path / "altered")
    orders, episodes = replay_inputs(tmp_path / "altered")
    assert int(episodes[0].action[k]) == new  # the copy reads back with the altered action
    simulate_recorded(orders, episodes[1])  # the other episode is untouched
    with pytest.raises(ReplayMismatchError, match=rf"episode 1/2 seed 3: decision k=\d+ .*differs.*"):
        simulate_recorded(orders, episodes[0])
    out = tmp_path / "out"
    assert main([str(tmp_path / "altered"), "--out", str(out), "--no-progress"]) == 2
    error = capsys.readouterr().err
    first = int(error.split("decision k=")[1].split()[0])
    assert first > k and "after the recorded action" in error, error
    assert not list(out.iterdir())  # nothing written
    # the decision named is the first whose request or critic state, replaying the altered actions, is not the
    # recorded one (an independent loop over the simulator)
    assert first == _first_difference(orders, episodes[0])


def _first_difference(orders, episode) -> int:
    sim = Simulator(orders)
    request = sim.reset(episode.seed)
    for i, action in enumerate(episode.action.tolist()):
        if (request.agent, request.conveyor, request.frame) != (episode.agent[i], episode.conveyor[i],
                                                                 episode.frame[i]) \
                or not np.array_equal(sim.global_state(), episode.global_state[i]):
            return i
        request = sim.step(action)
    raise AssertionError("the altered actions give the recorded episode")


def test_render_sh_writes_the_animation_and_the_gantt_chart_of_a_collected_bag(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    subprocess.run([ROOT / "scripts" / "collect.sh", "--orders", "LM", "--policy", "random", "--episodes", "2",
                    "--seed", "5", "--out", bag], check=True, capture_output=True, timeout=120)
    out = tmp_path / "render"
    result = subprocess.run([ROOT / "scripts" / "render.sh", bag, "--episode", "2", "--out", out, "--fps", "2"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    animation, gantt = out / "episode_6.mp4", out / "gantt_6.png"
    assert animation.read_bytes()[4:8] == b"ftyp" and 0 < animation.stat().st_size <= 3 << 20
    assert gantt.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "episode_6.mp4" in result.stdout
    assert b"code revision" in animation.read_bytes()


def test_render_sh_renders_an_episode_of_a_ros_recording(tmp_path: Path) -> None:
    """launch.sh --record: the ROS bag's episode re-simulates decision for decision; the labels are the policy ids
    the agent nodes answered with."""
    bag = tmp_path / "ros"
    with claim_domain_id() as domain_id:
        environment = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "ROS_LOG_DIR": str(tmp_path / "log")}
        launched = subprocess.run([ROOT / "scripts" / "launch.sh", "--episodes", "2", "--seed", "21", "--policy",
                                   "random", "--record", bag, "--run-dir", tmp_path / "run"], env=environment,
                                  capture_output=True, text=True, timeout=180)
    assert launched.returncode == 0, launched.stdout + launched.stderr
    orders, episodes = replay_inputs(bag)
    assert [(e.number, e.seed) for e in episodes] == [(1, 21), (2, 22)]
    episode = simulate_recorded(orders, episodes[1])
    assert set(episode.labels) == {tuple(read_episodes(bag).episodes[1].start.policies.values())}
    out = tmp_path / "render"
    result = subprocess.run([ROOT / "scripts" / "render.sh", bag, "--episode", "2", "--out", out, "--fps", "1",
                             "--no-progress"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert (out / "episode_22.mp4").stat().st_size > 0 and (out / "gantt_22.png").stat().st_size > 0


def test_headless_gif_and_comparison(tmp_path: Path) -> None:
    import imageio_ffmpeg

    out = tmp_path / "out"
    assert main(["--orders", "LM", "--seed", "7", "--policy", "first-valid", "--format", "gif", "--fps", "1",
                 "--out", str(out), "--no-progress"]) == 0
    orders = load_orders("LM")
    t_end = run_episode(Simulator(orders), resolve("first-valid", orders), 7).t_end
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out / "episode_7.gif"))
    assert frames == len(frame_ticks(t_end, 1, 100))
    assert (out / "gantt_7.png").stat().st_size > 0
    assert main(["--compare", "first-valid,F3-P7-R4-S2", "--orders", "LM", "--seed", "7", "--out", str(out)]) == 0
    assert (out / "compare_7.png").read_bytes()[:4] == b"\x89PNG"
    # each file names the command that made it and the code revision
    from PIL import Image

    assert b"--policy first-valid --format gif" in (out / "episode_7.gif").read_bytes()
    for name in ("gantt_7.png", "compare_7.png"):
        with Image.open(out / name) as image:
            assert "python -m aope_trainer.render.render" in image.text["Description"]
            assert "code revision" in image.text["Description"]


@pytest.mark.parametrize("argv, message", [
    (["--orders", "LM", "--policy", "cdsc"], "--policy needs --seed"),
    (["--seed", "1"], "give one of BAG, --policy SPEC or --compare"),
    (["--compare", "cdsc", "--seed", "1"], "--compare cdsc: expected two policy specs"),
    (["--policy", "cdsc", "--seed", "1", "--format", "avi"], "--format must be one of mp4, gif"),
    (["nowhere", "--episode", "1"], "BAG nowhere: no such file"),
])
def test_bad_arguments_are_one_line_before_any_work(argv: list[str], message: str, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_bag_cut_short_renders_an_episode_that_ended_before_the_cut_with_salvage(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with Collector(CollectorConfig(orders="LM", lockstep=1, chunk_bytes=256 << 10)) as collector:
        collector.collect(resolve("first-valid"), [1, 2, 3], tmp_path / "whole")
    [data] = [path.read_bytes() for path in (tmp_path / "whole").glob("*.mcap")]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    out = tmp_path / "out"
    assert main([str(cut), "--out", str(out), "--fps", "1", "--no-progress"]) == 2
    assert "--salvage" in capsys.readouterr().err
    assert main([str(cut), "--salvage", "--out", str(out), "--fps", "1", "--no-progress"]) == 0
    assert (out / "episode_1.mp4").exists() and (out / "gantt_1.png").exists()


def test_an_episode_the_bag_lacks_is_named(bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(bag), "--episode", "3", "--out", str(tmp_path)]) == 2
    error = capsys.readouterr().err
    assert "--episode 3" in error and "holds 2 episodes" in error, error

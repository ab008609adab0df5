"""Reading does not depend on where messages lie in a bag: messages shuffled within and across chunks, with the
channels interleaved (as a recorder writes them, in arrival order), read into the same episodes and transitions as
the writer's ordered files; salvaging such a file keeps the episodes that are complete before the damage."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from aope_agents.policies.registry import resolve
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.rosbag2_metadata import TopicSpec
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.bag_reader import BagCorruptError, McapFile, read_bag
from aope_trainer.data.collector import Collector, CollectorConfig, bag_topics
from aope_trainer.data.dataset import Dataset, IncompleteEpisodeWarning, read_dataset

SEEDS = (1, 2, 3)


@pytest.fixture(scope="module")
def ordered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One file per episode (one seed each), written by the collector in its own order."""
    root = tmp_path_factory.mktemp("order")
    with Collector(CollectorConfig(orders="LM")) as collector:
        for seed in SEEDS:
            collector.collect(resolve("random:0"), [seed], root / f"seed{seed}")
    bag = root / "ordered"
    bag.mkdir()
    for seed in SEEDS:
        [file] = (root / f"seed{seed}").glob("*.mcap")
        file.rename(bag / f"seed{seed}.mcap")
    return bag


def _messages(file: McapFile) -> list[tuple[str, int, bytes]]:
    return [(channel.topic, log_time, payload) for channel in file.channels.values()
            for log_time, payload in file.messages(channel.topic)]


def _write(files: list[McapFile], messages: list[tuple[str, int, bytes]], path: Path) -> Path:
    """The messages one by one in the given order, into small chunks, with the files' metadata records."""
    specs = {spec.name: spec for spec in bag_topics(Topics(""))}
    types = {channel.topic: file.topic_type(channel_id)
             for file in files for channel_id, channel in file.channels.items()}
    path.parent.mkdir(parents=True)
    with BagFileWriter(path, chunk_bytes=64 << 10) as writer:
        channels = {topic: writer.add_topic(specs.get(topic, TopicSpec(topic, type_name)))
                    for topic, type_name in types.items()}
        for name, values in files[0].metadata.items():
            writer.add_metadata(name, values)
        for topic, log_time, payload in messages:
            times = np.array([log_time], np.uint64)
            writer.write_block(channels[topic], times, times, np.frombuffer(payload, np.uint8)[None, :])
    return path


def _assert_same(shuffled: Dataset, ordered: Dataset, episodes: int) -> None:
    assert [e.uid for e in shuffled.episodes] == [e.uid for e in ordered.episodes][:episodes]
    for mine, theirs in zip(shuffled.episodes, ordered.episodes):
        assert (mine.t_end, mine.t_ofs, mine.terminal_reward) == (theirs.t_end, theirs.t_ofs, theirs.terminal_reward)
        assert mine.agents.keys() == theirs.agents.keys()
        pairs = [(mine.joint, theirs.joint)] + [(mine.agents[agent], theirs.agents[agent]) for agent in mine.agents]
        for columns, expected in pairs:
            for field in dataclasses.fields(columns):
                np.testing.assert_array_equal(getattr(columns, field.name), getattr(expected, field.name),
                                              err_msg=field.name)


def test_messages_in_any_order_read_like_the_ordered_files(ordered: Path, tmp_path: Path) -> None:
    files = read_bag(ordered)
    messages = [message for file in files for message in _messages(file)]
    order = np.random.default_rng(0).permutation(len(messages))
    shuffled = _write(files, [messages[i] for i in order], tmp_path / "shuffled" / "shuffled_0.mcap")
    assert len(read_bag(shuffled)[0].channel_ids("/aope/sim/applied")) == 1
    expected = read_dataset(ordered)
    _assert_same(read_dataset(shuffled), expected, len(SEEDS))
    bag, reference = read_episodes(shuffled), read_episodes(ordered)
    assert bag.topic_counts == reference.topic_counts
    assert [(r.uid, r.actions, r.topic_counts) for r in bag.episodes] == \
           [(r.uid, r.actions, r.topic_counts) for r in reference.episodes]


def test_salvage_of_a_shuffled_file_keeps_the_episodes_before_the_damage(ordered: Path, tmp_path: Path) -> None:
    files = read_bag(ordered)
    rng = np.random.default_rng(1)
    messages = []
    for file in files:  # episode after episode, each one's messages (clocks included) in a random order
        mine = _messages(file)
        messages.extend(mine[i] for i in rng.permutation(len(mine)))
    path = _write(files, messages, tmp_path / "damaged" / "damaged_0.mcap")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.8)])
    with pytest.raises(BagCorruptError, match=rf"{path.name}: truncated"):
        read_dataset(path)
    with pytest.warns(IncompleteEpisodeWarning):
        salvaged = read_dataset(path, salvage=True)
    assert 1 <= len(salvaged.episodes) < len(SEEDS) and salvaged.damage
    _assert_same(salvaged, read_dataset(ordered), len(salvaged.episodes))

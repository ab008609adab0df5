"""A bag continued by a respawned recorder (launch.sh --respawn): its files cut short by the recorder's death
recovered, so that the bag reads as one without salvaging (no ROS import).

A recorder killed at any moment leaves a file without its summary (recording.bag_writer: every chunk before the
cut is in it). The respawned recorder (parameter restarts > 0) calls `recover_bag` on the bag before it starts the
bag's next file: each file of the bag that an indexed read refuses is rewritten whole — through a side directory and
a rename — from what the salvage read keeps (recording.bag_reader), with the order data and replay record the
recorder writes at the start of every file (replay_data) and a RECOVERED_METADATA record saying what stopped the
scan; its per-episode losses stay visible to the loss check (an episode in flight at the death lacks its messages of
the gap). The respawned recorder's metadata.yaml lists every file.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from aope_sim_node.recording.bag_reader import BagCorruptError, McapFile, read_mcap
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.replay_data import write_replay_data
from aope_sim_node.recording.rosbag2_metadata import BagFileInfo, TopicSpec
from aope_sim_node.sim.orders import OrderSet

__all__ = ["RECOVERED_METADATA", "bag_file_name", "recover_bag"]

RECOVERED_METADATA = "aope.recovered"
"""The metadata record of a recovered file: `damage`, what stopped the salvage read of the file as it was cut."""
_INDEX = re.compile(r"_(\d+)\.mcap$")


def bag_file_name(directory: Path, index: int) -> Path:
    """The bag's file number `index` (from 0), as rosbag2 names them: <directory>/<name>_<index>.mcap."""
    return directory / f"{directory.name}_{index}.mcap"


def recover_bag(directory: Path, topics: Mapping[str, TopicSpec], orders: OrderSet | None,
                zstd_level: int) -> list[BagFileInfo]:
    """The info of each file of the bag `directory` (by file number), the files cut short recovered first (see the
    module docstring); `topics` are the recorder's, by name, `orders` its order data. BagError names a file whose
    channel is not one of `topics`."""
    files = sorted(directory.glob("*.mcap"), key=lambda path: int(m.group(1)) if (m := _INDEX.search(path.name))
                   else -1)
    infos = []
    for path in files:
        try:
            file = read_mcap(path)
        except BagCorruptError:
            infos.append(_rewrite(path, _salvaged(path), topics, orders, zstd_level))
            continue
        infos.append(_info(path, file, topics))
    return infos


def _salvaged(path: Path) -> McapFile:
    try:
        return read_mcap(path, salvage=True)
    except BagCorruptError as error:  # not even its header written: nothing to keep
        return McapFile(path=path, profile="", damage=str(error))


def _specs(file: McapFile, topics: Mapping[str, TopicSpec]) -> dict[int, TopicSpec]:
    unknown = sorted({channel.topic for channel in file.channels.values()} - set(topics))
    if unknown:
        raise BagError(f"{file.path}: topics {unknown} are not the recorder's: not a file of this bag")
    return {channel_id: topics[channel.topic] for channel_id, channel in file.channels.items()}


def _info(path: Path, file: McapFile, topics: Mapping[str, TopicSpec]) -> BagFileInfo:
    times = [block.log_times for blocks in file.blocks.values() for block in blocks if len(block.log_times)]
    stamps = np.concatenate(times) if times else np.zeros(1, np.uint64)
    return BagFileInfo(path.name, list(dict.fromkeys(_specs(file, topics).values())), file.message_counts(),
                       int(stamps.min()), int(stamps.max()))


def _rewrite(path: Path, file: McapFile, topics: Mapping[str, TopicSpec], orders: OrderSet | None,
             zstd_level: int) -> BagFileInfo:
    specs = _specs(file, topics)
    with tempfile.TemporaryDirectory(prefix=".recovering-", dir=path.parent) as side:
        with BagFileWriter(Path(side) / path.name, zstd_level=zstd_level, fsync=True) as writer:
            write_replay_data(writer, orders, {})
            writer.add_metadata(RECOVERED_METADATA, {"damage": file.damage or ""})
            channels = {channel_id: writer.add_topic(spec) for channel_id, spec in specs.items()}
            for channel_id, blocks in file.blocks.items():
                for block in blocks:
                    writer.write_block(channels[channel_id], block.log_times, block.log_times, block.payloads)
                writer.end_chunk()  # a topic's messages in chunks of their own: the training reader skips some
        os.replace(Path(side) / path.name, path)
    return dataclasses.replace(writer.info(), path=path.name)

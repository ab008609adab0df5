"""Damaged bags: a truncated or corrupted file gives an error naming it; salvage keeps the complete episodes
before the damage."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from aope_agents.policies.registry import resolve
from mcap.reader import make_reader

from aope_sim_node.recording.bag_writer import CHUNK_CRC_FRAME
from aope_sim_node.recording.bag_reader import BagCorruptError, read_mcap
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import IncompleteEpisodeWarning, read_dataset


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("damage") / "whole"
    # lockstep 1 and small chunks: each episode lies in its own chunks, in seed order
    with Collector(CollectorConfig(orders="LM", lockstep=1, chunk_bytes=256 << 10)) as collector:
        collector.collect(resolve("first-valid"), [1, 2, 3, 4], out)
    return out


def _copy(bag: Path, tmp_path: Path) -> Path:
    target = tmp_path / "damaged"
    shutil.copytree(bag, target)
    return next(target.glob("*.mcap"))


def test_truncated_file_names_itself_and_salvage_keeps_earlier_episodes(bag: Path, tmp_path: Path) -> None:
    path = _copy(bag, tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(BagCorruptError, match=rf"{path.name}: truncated.*salvage=True"):
        read_dataset(path.parent)
    with pytest.warns(IncompleteEpisodeWarning):
        salvaged = read_dataset(path.parent, salvage=True)
    seeds = [episode.seed for episode in salvaged.episodes]
    assert seeds and seeds == [1, 2, 3, 4][: len(seeds)] and len(seeds) < 4
    assert salvaged.damage and path.name in salvaged.damage[0]


def test_corrupted_chunk_is_detected(bag: Path, tmp_path: Path) -> None:
    path = _copy(bag, tmp_path)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(BagCorruptError, match=path.name):
        read_mcap(path)
    salvaged = read_mcap(path, salvage=True)
    assert salvaged.damage is not None


def _first_chunk_data(path: Path) -> tuple[int, int]:
    """(offset, length) of the first chunk's compressed data (after its header fields and compression name)."""
    with path.open("rb") as stream:
        index = make_reader(stream).get_summary().chunk_indexes[0]
    return index.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len(index.compression) + 8, index.compressed_size


@pytest.mark.parametrize("where", ["frame", "crc_frame"])
def test_a_flipped_byte_in_a_chunks_compressed_data_or_its_crc_frame_is_detected(bag: Path, tmp_path: Path,
                                                                                where: str) -> None:
    path = _copy(bag, tmp_path)
    data = bytearray(path.read_bytes())
    start, length = _first_chunk_data(path)
    data[start + length // 2 if where == "frame" else start + length - CHUNK_CRC_FRAME.size] ^= 0x10
    path.write_bytes(bytes(data))
    message = "CRC mismatch of its compressed data" if where == "frame" else "the CRC frame .* is damaged or missing"
    with pytest.raises(BagCorruptError, match=rf"{path.name}: chunk at byte \d+: {message}"):
        read_mcap(path)


def test_not_an_mcap_file(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello, this is not a bag at all")
    with pytest.raises(BagCorruptError, match="x.mcap: not an MCAP file"):
        read_mcap(path)

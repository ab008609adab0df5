"""Damaged bags: a truncated or corrupted file gives an error naming it and the CLI flag that salvages it; salvage
keeps every episode that ended before the damage complete, and loses only the episode in flight (the chunks hold
whole episodes, chunking.EpisodeChunks)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from aope_agents.policies.registry import resolve
from mcap.reader import make_reader

from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.replay_data import orders_from_bag, write_replay_data
from aope_sim_node.recording.bag_writer import CHUNK_CRC_FRAME, BagFileWriter
from aope_sim_node.recording.bag_reader import BagCorruptError, bag_files, read_mcap
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import VecSimulator
from aope_trainer.data.collector import Collector, CollectorConfig, EpisodeBagWriter, simulate_batch
from aope_trainer.data.dataset import IncompleteEpisodeWarning, read_dataset


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("damage") / "whole"
    # lockstep 1 and small chunks: each episode lies in its own chunks, in seed order
    with Collector(CollectorConfig(orders="LM", lockstep=1, chunk_bytes=256 << 10)) as collector:
        collector.collect(resolve("first-valid"), [1, 2, 3, 4], out)
    return out


def assert_salvage_loses_only_the_episode_in_flight(bag: Path, tmp_path: Path, cuts: list[float],
                                                    in_flight: int = 1) -> list[int]:
    """Cut the bag's (one) file at each fraction of its size and salvage it: every episode whose end is kept is
    complete (and the /clock messages of those episodes are kept), at most `in_flight` episodes of which something
    is kept are not (those written at the cut: one, or a lockstep batch), the complete ones are the first ones, and
    a later cut keeps at least as many. Returns the complete episodes per cut."""
    whole = read_episodes(bag)
    assert whole.episodes and all(record.complete for record in whole.episodes)
    uids = [record.uid for record in whole.episodes]
    [data] = [path.read_bytes() for path in bag_files(bag)]
    kept = []
    for cut in cuts:
        path = tmp_path / f"cut{cut:.3f}.mcap"
        path.write_bytes(data[: int(len(data) * cut)])
        salvaged = read_episodes(path, salvage=True)
        finished = [record for record in salvaged.episodes if record.end is not None]
        assert all(record.complete for record in finished), (cut, [(r.uid, r.problems) for r in finished])
        assert salvaged.lost_messages() == 0, cut  # /clock too, counted over the bag
        incomplete = [record.uid for record in salvaged.episodes if not record.complete]
        assert len(incomplete) <= in_flight, (cut, [(r.uid, r.problems) for r in salvaged.episodes if not r.complete])
        complete = [record.uid for record in salvaged.episodes if record.complete]
        assert complete == uids[: len(complete)], cut
        kept.append(len(complete))
    assert kept == sorted(kept), kept
    return kept


@pytest.mark.parametrize("lockstep", [1, 2])
def test_a_collection_cut_anywhere_keeps_every_episode_before_the_cut(tmp_path: Path, lockstep: int) -> None:
    """A cut loses the episode being written (or the lockstep batch, simulated and written together), never one
    before it: the collector's half of the layout that test_recorder_standalone checks for a ROS recording."""
    out = tmp_path / "bag"
    with Collector(CollectorConfig(orders="LM", lockstep=lockstep, chunk_bytes=256 << 10)) as collector:
        collector.collect(resolve("random:3"), range(1, 7), out)
    kept = assert_salvage_loses_only_the_episode_in_flight(out, tmp_path, [i / 20 for i in range(1, 20)],
                                                           in_flight=lockstep)
    assert kept[9] >= 2 and kept[-1] >= 6 - lockstep, kept  # at half the size about half the six episodes


def test_what_flush_wrote_is_in_the_file_before_it_is_finished(tmp_path: Path) -> None:
    """BagFileWriter.flush(): the file as a process killed right after it leaves it (a copy of the open file)
    salvages every episode written before the flush, with the order data written before the first."""
    orders = load_orders("LM")
    policy = resolve("first-valid")
    simulator = VecSimulator(orders, 1)
    with BagFileWriter(tmp_path / "open.mcap", fsync=True) as writer:
        out = EpisodeBagWriter(writer, orders, Topics(""), 0, simulator.backend)
        write_replay_data(writer, orders, {})
        out.write_policy_infos(policy)
        for seed in (1, 2):
            out.write_batch(simulate_batch(simulator, policy, [seed], seed - 1))
        writer.flush()
        shutil.copy(writer.path, tmp_path / "killed.mcap")
    salvaged = read_episodes(tmp_path / "killed.mcap", salvage=True)
    assert [(record.seed, record.complete) for record in salvaged.episodes] == [(1, True), (2, True)]
    assert orders_from_bag(salvaged.files[0]).sha256 == orders.sha256


def _copy(bag: Path, tmp_path: Path) -> Path:
    target = tmp_path / "damaged"
    shutil.copytree(bag, target)
    return next(target.glob("*.mcap"))


def test_truncated_file_names_itself_and_salvage_keeps_earlier_episodes(bag: Path, tmp_path: Path) -> None:
    path = _copy(bag, tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(BagCorruptError, match=rf"{path.name}: truncated.*inspect_bag.sh --salvage"):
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

"""The fast write path: the C++ record builder writes the numpy encoder's bytes, in any row order; a non-finite
value found on a compression thread still names its message and field and leaves a readable file; payloads
handed over to the writer give the file of payloads copied at once; a batch whose
rows come in any order reads back, with every reader, as the same complete episodes; and the clocks of a whole
batch follow the simulator node's rule."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from aope_agents.policies.registry import resolve
from aope_interfaces_py import codec
from aope_interfaces_py.agents import CLOCK_PERIOD_TICKS, AgentId
from aope_interfaces_py.topics import Topics
from aope_sim_node.sim import _core
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.rosbag2_metadata import OfferedQos, TopicSpec, write_bag_metadata
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.sim.simulator import VecSimulator
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.recording.stamps import clock_ticks, episode_clock_ticks
from aope_sim_node.recording.wire_blocks import BlockEncoder, encode_block, layout_for
from aope_trainer.data.collector import EpisodeBagWriter, EpisodeBatch, simulate_batch
from tests.test_bag_conformance import independent_readings

N = 300
STATE = 17


def _applied(rng: np.random.Generator) -> tuple[object, dict[str, object]]:
    """A decision_applied layout and columns for N messages: arrays, int columns and one constant."""
    prototype = codec.DecisionAppliedMsg(run=2, episode=0, seed=0, k=0, agent=AgentId.PC, conveyor=1, frame=0,
                                         applied_frame=0, action=0, log_prob=0.0, global_state=np.zeros(STATE),
                                         policy="random:0")
    frame = rng.integers(0, 10**6, N)
    columns = {"run": 2, "episode": rng.integers(0, 9, N), "seed": rng.integers(0, 1000, N), "k": np.arange(N),
               "agent": int(AgentId.PC), "conveyor": rng.integers(0, 2, N).astype(np.int8),
               "frame": frame, "applied_frame": frame + rng.integers(0, 3, N), "action": rng.integers(0, 3, N),
               "log_prob": rng.normal(size=N),
               "global_state": rng.normal(size=(N, STATE))}
    return layout_for(prototype), columns


def test_block_encoder_writes_the_numpy_encoders_bytes_in_any_row_order() -> None:
    layout, columns = _applied(np.random.default_rng(1))
    expected = encode_block(layout, columns, N)
    rows = np.random.default_rng(2).permutation(N)
    record_bytes = 31 + layout.message_bytes
    records = np.full((N, record_bytes), 0xAA, np.uint8)  # payloads inside larger rows, as in the bag writer
    BlockEncoder(layout, columns).fill(rows, records[:, 31:])
    np.testing.assert_array_equal(records[:, 31:], expected[rows])
    assert (records[:, :31] == 0xAA).all()


def test_block_encoder_names_the_message_and_field_of_a_non_finite_value() -> None:
    layout, columns = _applied(np.random.default_rng(3))
    columns["global_state"][123, 5] = np.inf
    out = np.empty((N, layout.message_bytes), np.uint8)
    with pytest.raises(codec.NonFiniteError, match=r"message 123, field 'global_state': inf is not finite"):
        BlockEncoder(layout, columns).fill(np.arange(N), out)
    with pytest.raises(codec.NonFiniteError, match=r"message 0, field 'log_prob': nan"):
        BlockEncoder(layout, {**columns, "log_prob": np.nan})


def test_a_fill_failing_on_a_compression_thread_is_raised_and_its_chunk_left_out(tmp_path: Path) -> None:
    layout, columns = _applied(np.random.default_rng(4))
    columns["log_prob"][N - 1] = np.nan
    encoder = BlockEncoder(layout, columns)
    path = tmp_path / "bad" / "bad_0.mcap"
    good = encode_block(layout, {**columns, "log_prob": 0.5}, N)
    with pytest.raises(codec.NonFiniteError, match=rf"message {N - 1}, field 'log_prob'"):
        with BagFileWriter(path, chunk_bytes=64 << 10) as writer:
            channel = writer.add_topic(TopicSpec("/t", "std_msgs/msg/Float64MultiArray", OfferedQos(depth=1)))
            writer.write_block(channel, np.arange(N), np.arange(N), good)
            writer.write_records(channel, np.arange(N, 2 * N), np.arange(N, 2 * N), layout.message_bytes,
                                 lambda begin, end, out: encoder.fill(np.arange(begin, end), out))
    info = writer.info()
    assert 0 < info.message_count < 2 * N  # the chunk holding the last row is missing, the others are there
    with path.open("rb") as stream:
        reader = make_reader(stream)
        times = [message.log_time for _, _, message in reader.iter_messages()]
        assert reader.get_summary().statistics.message_count == info.message_count == len(times)
        [rosbag2] = [record.metadata for record in reader.iter_metadata() if record.name == "rosbag2"]
        assert yaml.safe_load(rosbag2["serialized_metadata"])["message_count"] == info.message_count
    assert set(range(N)) <= set(times) and 2 * N - 1 not in times


def test_payloads_handed_over_to_the_writer_give_the_same_file(tmp_path: Path) -> None:
    """write_block(handed_over=True) copies the payloads later, on the compression threads, and keeps them alive
    until then: the same bytes as a block copied at once, over many chunks."""
    layout, columns = _applied(np.random.default_rng(6))
    payloads = encode_block(layout, columns, N)
    files = []
    for handed_over in (False, True):
        path = tmp_path / f"handed_over_{handed_over}" / "bag_0.mcap"
        with BagFileWriter(path, chunk_bytes=16 << 10) as writer:
            channel = writer.add_topic(TopicSpec("/t", "std_msgs/msg/Float64MultiArray", OfferedQos(depth=1)))
            for block in range(4):
                times = np.arange(block * N, (block + 1) * N)
                writer.write_block(channel, times, times, payloads.copy(), handed_over=handed_over)
        files.append(path.read_bytes())
    assert files[0] == files[1]
    with (tmp_path / "handed_over_True" / "bag_0.mcap").open("rb") as stream:
        messages = [(message.log_time, message.data) for _, _, message in make_reader(stream).iter_messages()]
    assert [time for time, _ in messages] == list(range(4 * N))
    assert all(data == payloads[time % N].tobytes() for time, data in messages)


def test_message_headers_are_mcap_message_records() -> None:
    records = np.full((3, 40), 0xAA, np.uint8)
    times = np.array([7, 2**40, 2**64 - 1], np.uint64)
    _core.fill_message_headers(records, 513, 2**32 - 3, times, times[::-1].copy())
    for i, row in enumerate(records):
        assert row[:31].tobytes() == struct.pack("<BQHIQQ", 5, 31, 513, 2**32 - 3 + i, times[i], times[2 - i])
        assert (row[31:] == 0xAA).all()
    with pytest.raises(ValueError, match="sequence out of the uint16/uint32 range"):
        _core.fill_message_headers(records, 1, 2**32 - 2, times, times)


def _shuffled(batch: EpisodeBatch, seed: int) -> EpisodeBatch:
    rng = np.random.default_rng(seed)
    decisions = {}
    for agent, columns in batch.decisions.items():
        order = rng.permutation(len(columns["k"]))
        decisions[agent] = {name: values[order] for name, values in columns.items()}
    return EpisodeBatch(batch.policy, batch.summaries, decisions)


def _write(directory: Path, batch: EpisodeBatch, orders: OrderSet) -> Path:
    with BagFileWriter(directory / f"{directory.name}_0.mcap", chunk_bytes=256 << 10) as writer:
        out = EpisodeBagWriter(writer, orders, Topics(""), 0, "cpp")
        out.write_policy_infos(batch.policy)
        out.write_batch(batch)
    write_bag_metadata(directory, [writer.info()])
    return directory


def test_rows_in_any_order_read_back_as_the_same_complete_episodes(tmp_path: Path, lm: OrderSet) -> None:
    batch = simulate_batch(VecSimulator(lm, 3), resolve("random:1"), [11, 12, 13], 0)
    in_order = _write(tmp_path / "in_order", batch, lm)
    shuffled = _write(tmp_path / "shuffled", _shuffled(batch, 5), lm)
    readings = independent_readings(shuffled)
    assert readings == independent_readings(in_order)
    ours, by_rosbags, by_mcap_ros2, _ = readings
    assert by_rosbags == ours and by_mcap_ros2 == ours
    episodes = read_episodes(shuffled).episodes
    assert [record.complete for record in episodes] == [True] * 3
    assert sorted(record.seed for record in episodes) == [11, 12, 13]


def _reference_clocks(targets: list[int]) -> list[int]:
    """The simulator node's /clock rule, one target at a time: each target once, and while the next one is more than
    a period ahead, one clock a period after the last."""
    clocks = [targets[0]]
    for target in targets[1:]:
        while target - clocks[-1] > CLOCK_PERIOD_TICKS:
            clocks.append(clocks[-1] + CLOCK_PERIOD_TICKS)
        clocks.append(target)
    return clocks


def test_clock_ticks_of_many_episodes_follow_the_simulator_nodes_rule() -> None:
    rng = np.random.default_rng(6)
    episodes = []
    for n in (1, 2, 7, 30):
        steps = rng.choice([0, 1, CLOCK_PERIOD_TICKS, CLOCK_PERIOD_TICKS + 1, 5 * CLOCK_PERIOD_TICKS - 3], n - 1)
        episodes.append(np.concatenate([[0], np.cumsum(steps)]).tolist())
    starts = np.cumsum([0] + [len(targets) for targets in episodes[:-1]])
    clocks, counts = episode_clock_ticks(np.concatenate(episodes), starts)
    expected = [_reference_clocks(targets) for targets in episodes]
    assert clocks.tolist() == [tick for one in expected for tick in one]
    assert counts.tolist() == [len(one) for one in expected]
    assert clock_ticks(episodes[3]).tolist() == expected[3]

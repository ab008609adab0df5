"""The dataset reader: episodes by uid (interleaved lockstep episodes and several files), transitions with all the
frameworks need, the §15 rewards with the episode's t_ofs, and clear handling of incomplete or foreign bags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aope_agents.learned.frameworks import JOINT_REWARD, REWARD_KEYS
from aope_agents.policies.registry import resolve
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.sim.simulator import VecSimulator
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.recording.wire_blocks import encode_block, layout_for
from aope_trainer.data.collector import (
    Collector,
    CollectorConfig,
    EpisodeBagWriter,
    EpisodeBatch,
    bag_topics,
    simulate_batch,
)
from aope_trainer.data.dataset import IncompleteEpisodeWarning, read_dataset
from aope_trainer.data.rewards import global_rewards, illr_rewards, terminal_reward
from tests.conftest import VECTORS, read_trace


@pytest.fixture(scope="module")
def lockstep_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dataset") / "lockstep"
    with Collector(CollectorConfig(orders="LM", workers=2, lockstep=3)) as collector:
        collector.collect(resolve("random:0"), range(1, 7), out)
    return out


def test_transitions_of_a_reference_trace(tmp_path: Path) -> None:
    _, decisions, end = read_trace(VECTORS / "LM_seed1_first-valid.jsonl.gz")
    with Collector(CollectorConfig(orders="LM")) as collector:
        collector.collect(resolve("first-valid"), [1], tmp_path / "bag")
    data = read_dataset(tmp_path / "bag")
    [episode] = data.episodes
    assert episode.t_end == end["t_end"] and episode.t_ofs == 6.6 and data.n_transitions == len(decisions)
    r_g = terminal_reward(end["t_end"], 6.6)
    assert episode.terminal_reward == pytest.approx(r_g)
    joint = episode.joint
    np.testing.assert_array_equal(joint.k, np.arange(len(decisions)))
    np.testing.assert_array_equal(joint.reward, global_rewards(len(decisions), r_g))
    for agent in AgentId:
        rows = [d for d in decisions if d["agent"] == agent.name]
        transitions = episode.agents[agent]
        np.testing.assert_allclose(transitions.actor_input, [d["actor_input"] for d in rows], rtol=0, atol=1e-9)
        np.testing.assert_allclose(transitions.global_state, [d["global_state"] for d in rows], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(transitions.action, [d["action"] for d in rows])
        np.testing.assert_array_equal(transitions.log_prob, 0.0)
        assert set(transitions.policy) == {"first-valid"}
        frames = np.array([d["frame"] for d in rows])
        np.testing.assert_array_equal(transitions.rewards["ILLR"], illr_rewards(agent, frames, end["t_end"]))
        np.testing.assert_array_equal(transitions.rewards["ILGR"], global_rewards(len(rows), r_g))
        np.testing.assert_array_equal(transitions.rewards["CDIC"], transitions.rewards["ILGR"])
        assert {*transitions.rewards, JOINT_REWARD} == set(REWARD_KEYS)  # a column for each framework's reward
        # the joint sequence points back at the agent's rows
        mine = joint.agent == agent
        np.testing.assert_array_equal(joint.agent_index[mine], np.arange(len(rows)))
        np.testing.assert_array_equal(joint.global_state[mine], transitions.global_state)
    fr = episode.agents[AgentId.FR].rewards["ILLR"]
    np.testing.assert_allclose(fr[:3], [0.0, 0.1, 0.2])  # the reset quirk of §15.3


def test_interleaved_episodes_from_several_files_read_by_uid(lockstep_bag: Path) -> None:
    data = read_dataset(lockstep_bag)
    assert [e.uid for e in data.episodes] == [(0, i, i + 1) for i in range(6)]
    assert not data.skipped
    random_log_probs = data.agent(AgentId.PR1).log_prob
    assert (random_log_probs <= 0).all() and (random_log_probs < 0).any()
    pooled = data.agent(AgentId.PC)
    assert len(pooled) == sum(len(e.agents[AgentId.PC]) for e in data.episodes)
    assert pooled.actor_input.shape[1] == 28 + 16 + 1 and pooled.mask.shape[1] == 16
    np.testing.assert_array_equal(np.unique(pooled.episode), np.arange(6))
    for episode in data.episodes:
        assert episode.joint.frame.tolist() == sorted(episode.joint.frame.tolist())


def test_incomplete_episode_is_skipped_with_a_warning(tmp_path: Path, lm: OrderSet) -> None:
    # a bag whose second episode has no end: only the first is a training episode
    batch = simulate_batch(VecSimulator(lm, 2), resolve("first-valid"), [1, 2], 0)
    with BagFileWriter(tmp_path / "cut" / "cut_0.mcap") as writer:
        out = EpisodeBagWriter(writer, lm, Topics(""), 0, "cpp")
        # both episodes' decisions, the first's start and end, the second's start only
        out.write_batch(EpisodeBatch(batch.policy, batch.summaries[:1], batch.decisions))
        second = batch.summaries[1]
        out.write_messages(out.topics.episode_start, [0], [out.episode_start(second["episode"], second["seed"],
                                                                              batch.policy)])
    with pytest.warns(IncompleteEpisodeWarning, match="seed 2 skipped: no episode_end"):
        data = read_dataset(tmp_path / "cut" / "cut_0.mcap")
    assert [e.seed for e in data.episodes] == [1] and data.skipped[0][0] == (0, 1, 2)
    assert len(bag_topics(out.topics)) == len(out.channels)


def test_other_wire_version_is_refused(tmp_path: Path) -> None:
    other = codec.WIRE_VERSION + 1
    path = tmp_path / f"v{other}" / f"v{other}_0.mcap"
    message = codec.ReadyMsg(pid=1, role="x", node="/x")
    layout = layout_for(message)
    payload = encode_block(layout, {"pid": 1}, 1)
    payload[0, len(layout.prefix) : len(layout.prefix) + 8] = np.frombuffer(np.float64(other).tobytes(), np.uint8)
    with BagFileWriter(path) as writer:
        channel = writer.add_topic(bag_topics(Topics(""))[0])
        writer.write_block(channel, np.zeros(1, np.uint64), np.zeros(1, np.uint64), payload)
    with pytest.raises(codec.CodecError, match=rf"v{other}_0.mcap.*wire-format version {other} is not supported"):
        read_episodes(path)


def test_answers_and_clock_lie_in_chunks_of_their_own_which_skip_answers_does_not_decompress(
        lockstep_bag: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from mcap.reader import make_reader

    from aope_interfaces_py.topics import is_answer_topic
    from aope_sim_node.recording import bag_reader

    answer_chunks: set[tuple[str, int]] = set()
    for path in lockstep_bag.glob("*.mcap"):
        with path.open("rb") as stream:
            summary = make_reader(stream).get_summary()
        for index in summary.chunk_indexes:
            topics = {summary.channels[channel].topic for channel in index.message_index_offsets}
            answers = {topic for topic in topics if is_answer_topic(topic) or topic.endswith("/clock")}
            assert answers in (set(), topics), f"{path.name}: a chunk mixes {sorted(topics)}"
            if answers:
                answer_chunks.add((path.name, index.chunk_start_offset))
    assert answer_chunks
    decompressed: set[tuple[str, int]] = set()
    original = bag_reader._decompress_chunk
    monkeypatch.setattr(bag_reader, "_decompress_chunk",
                        lambda path, data, offset, library: decompressed.add((path.name, offset))
                        or original(path, data, offset, library))
    lean = read_episodes(lockstep_bag, skip_answers=True)
    assert decompressed and answer_chunks.isdisjoint(decompressed)
    whole = read_episodes(lockstep_bag)
    assert answer_chunks <= decompressed
    assert lean.topic_counts == whole.topic_counts
    assert [record.uid for record in lean.episodes] == [record.uid for record in whole.episodes]
    for full, skipped in zip(whole.episodes, lean.episodes):
        assert skipped.complete and full.complete and skipped.actions == 0 < full.actions
        np.testing.assert_array_equal(skipped.applied.global_state, full.applied.global_state)

"""Headless collection: the bag holds the decisions of the reference traces and of the one-episode driver, for any
number of workers and any lockstep width, one file per worker."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from aope_agents.rollout.episode import run_episode
from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.replay_data import orders_from_bag
from aope_sim_node.recording.bag_reader import read_bag
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.sim.orders import OrderSet
from aope_trainer.data.collector import Collector, CollectorConfig, bag_topics, main
from tests.conftest import VECTORS, read_trace


def _applied_actions(path: Path) -> dict[int, list[int]]:
    return {record.seed: record.applied.action.tolist() for record in read_episodes(path).episodes}


@pytest.mark.parametrize("trace_name", ["LM_seed1_first-valid.jsonl.gz", "LM_seed2_random902.jsonl.gz"])
def test_bag_reproduces_the_reference_trace(tmp_path: Path, trace_name: str) -> None:
    trace = VECTORS / trace_name
    header, decisions, end = read_trace(trace)
    policy = "first-valid" if header["policy"] == "first-valid" else f"replay:{trace}"
    with Collector(CollectorConfig(orders=header["dataset"], lockstep=1)) as collector:
        collector.collect(resolve(policy), [header["seed"]], tmp_path / "bag")
    [record] = read_episodes(tmp_path / "bag").episodes
    assert record.complete, record.problems
    assert record.end.t_end == end["t_end"] and record.decisions == end["decisions"]
    applied = record.applied
    assert applied.k.tolist() == [d["k"] for d in decisions]
    assert [AGENT_NAMES[a] for a in applied.agent] == [d["agent"] for d in decisions]
    assert applied.frame.tolist() == [d["frame"] for d in decisions]
    assert applied.action.tolist() == [d["action"] for d in decisions]
    np.testing.assert_allclose(applied.global_state, [d["global_state"] for d in decisions], rtol=0, atol=1e-9)
    for agent in AgentId:
        rows = [d for d in decisions if d["agent"] == agent.name]
        requests = record.requests[agent]
        np.testing.assert_array_equal(requests.mask, [d["mask"] for d in rows])
        np.testing.assert_allclose(requests.actor_input, [d["actor_input"] for d in rows], rtol=0, atol=1e-9)


def test_collect_equals_the_episode_driver_for_any_workers_and_lockstep(tmp_path: Path, lm: OrderSet) -> None:
    seeds = [11, 12, 13]
    policy = resolve("fr=F3,pc=random:2,pr1=R4,pr2=S2")
    sim = Simulator(lm)
    expected: dict[int, list[int]] = {}
    ends = {}
    for seed in seeds:
        actions: list[int] = []
        ends[seed] = run_episode(sim, policy, seed, lambda request, action, log_prob: actions.append(action))
        expected[seed] = actions
    with Collector(CollectorConfig(orders="LM", lockstep=2)) as collector:
        result = collector.collect(policy, seeds, tmp_path / "one")
        assert _applied_actions(tmp_path / "one") == expected
        # the same collector (same worker state) again: nothing carries over between calls
        collector.collect(policy, seeds[::-1], tmp_path / "again")
        assert _applied_actions(tmp_path / "again") == expected
    assert [e["t_end"] for e in result.episodes] == [ends[s].t_end for s in seeds]
    with Collector(CollectorConfig(orders="LM", workers=2, lockstep=1)) as collector:
        result = collector.collect(policy, seeds, tmp_path / "two")
    assert _applied_actions(tmp_path / "two") == expected
    files = sorted(p.name for p in (tmp_path / "two").glob("*.mcap"))
    assert files == ["two_0.mcap", "two_1.mcap"] and len(result.files) == 2
    info = yaml.safe_load((tmp_path / "two" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == files
    bag = read_episodes(tmp_path / "two")
    assert [r.uid for r in bag.episodes] == [(0, i, s) for i, s in enumerate(seeds)]
    assert bag.lost_messages() == 0
    assert {name: ids for name, ids in bag.episodes[0].policies().items()} == {
        "FR": ["F3"], "PC": ["random:2"], "PR1": ["R4"], "PR2": ["S2"]}


def test_bag_embeds_what_replay_needs(tmp_path: Path, lm: OrderSet) -> None:
    with Collector(CollectorConfig(orders="LM")) as collector:
        collector.collect(resolve("first-valid"), [3], tmp_path / "bag")
    bag = read_episodes(tmp_path / "bag")
    orders = orders_from_bag(bag.files[0])
    assert orders.id() == lm.id() and orders.t_ofs == lm.t_ofs
    record = bag.episodes[0]
    assert record.start.orders_sha256 == lm.sha256 and record.start.seed == 3
    # the recorded actions replay to the recorded end
    sim = Simulator(orders)
    step = sim.reset(record.seed)
    for action in record.applied.action.tolist():
        step = sim.step(action)
    assert step.t_end == record.end.t_end


def test_cli_writes_a_bag_and_refuses_a_used_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["--orders", "LM", "--policy", "first-valid", "--episodes", "2", "--seed", "1", "--out", str(out)]) == 0
    assert "makespan 5118.9 s" in capsys.readouterr().out
    assert [r.seed for r in read_episodes(out).episodes] == [1, 2]
    assert main(["--orders", "LM", "--policy", "first-valid", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    with pytest.raises(BagError, match="not empty"), Collector(CollectorConfig()) as collector:
        collector.collect(resolve("first-valid"), [1], out)


def test_inspect_bag_reports_topics_episodes_and_losses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from aope_sim_node.recording.inspect_bag import main as inspect_main

    with Collector(CollectorConfig(orders="LM", lockstep=2)) as collector:
        collector.collect(resolve("fr=F3,pc=random:1,pr1=R4,pr2=first-valid"), [7, 8], tmp_path / "bag")
    report_path = tmp_path / "report.json"
    assert inspect_main([str(tmp_path / "bag"), "--json", str(report_path)]) == 0
    assert "seed 7" in capsys.readouterr().out
    report = json.loads(report_path.read_text())
    assert report["lost_messages"] == 0 and report["complete"]
    assert report["topics"]["/aope/sim/episode_end"] == 2 and report["topics"]["/clock"] > 0
    assert [e["seed"] for e in report["episodes"]] == [7, 8]
    first = report["episodes"][0]
    assert first["complete"] and first["duplicate_answers"] == 0 and first["makespan_s"] > 0
    assert first["policies"] == {"FR": ["F3"], "PC": ["random:1"], "PR1": ["R4"], "PR2": ["first-valid"]}
    assert sum(first["decisions"].values()) == report["topics"]["/aope/sim/applied"] - sum(
        report["episodes"][1]["decisions"].values())
    assert inspect_main([str(tmp_path / "missing")]) == 2


def test_a_bag_that_lacks_one_answer_is_incomplete_and_inspect_bag_says_so(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """The episode end counts the answers the simulator received: a bag without one of them is not complete (the
    issue: a recorder that missed a third of the answers reported 0 lost and inspect_bag 'complete')."""
    from aope_sim_node.recording.inspect_bag import main as inspect_main

    with Collector(CollectorConfig(orders="LM")) as collector:
        collector.collect(resolve("random:1"), [7], tmp_path / "bag")
    [file] = read_bag(tmp_path / "bag")
    answers = Topics("").action(AgentId.PC)
    out = tmp_path / "lacking"
    with BagFileWriter(out / "lacking_0.mcap") as writer:
        channels = {spec.name: writer.add_topic(spec) for spec in bag_topics(Topics(""))}
        dropped = 0
        for channel_id, channel in file.channels.items():
            for block in file.blocks.get(channel_id, []):
                keep = slice(1, None) if channel.topic == answers and not dropped else slice(None)
                dropped += channel.topic == answers and not dropped
                writer.write_block(channels[channel.topic], block.log_times[keep], block.log_times[keep],
                                   block.payloads[keep])
    [episode] = read_episodes(out).episodes
    assert not episode.complete and any(answers in problem for problem in episode.problems), episode.problems
    assert read_episodes(out).lost_messages() == 1
    assert inspect_main([str(out)]) == 1
    assert "INCOMPLETE" in capsys.readouterr().out
    assert inspect_main([str(tmp_path / "bag")]) == 0

"""Every bag format written so far still reads, each from a fixture of one LM episode (seed 5, F3-P7-R4-S2):

- wire_v1_lm_seed5: collect.sh at 441543e (wire version 1: policy_info without the run id);
- wire_v2_replay_at_end_lm_seed5: launch.sh --record at 207ee21, before the crash-safe bags (tracker 16): the order
  data and the replay record at the end of the file, an episode's messages in arrival order;
- wire_v2_replay_at_start_lm_seed5: launch.sh --record at cb4a81c, after them: the order data and a first replay
  record at the file's start, each episode's start before its other messages, a fuller replay record at the end."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AgentId
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.replay_data import orders_from_bag
from aope_sim_node.sim.orders import load_orders
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import Dataset, read_dataset

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "tests" / "data" / "bags"
OLD_BAGS = ("wire_v1_lm_seed5", "wire_v2_replay_at_end_lm_seed5", "wire_v2_replay_at_start_lm_seed5")


@pytest.fixture(scope="module")
def new_bag(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("compat") / "new"
    with Collector(CollectorConfig(orders="LM")) as collector:
        collector.collect(resolve("F3-P7-R4-S2", load_orders("LM")), [5], out)
    return read_dataset(out)


@pytest.mark.parametrize("name", OLD_BAGS)
def test_an_old_bag_gives_the_transitions_of_a_new_one(name: str, new_bag: Dataset) -> None:
    old_bag = BAGS / name
    old = read_dataset(old_bag)
    assert [e.t_end for e in old.episodes] == [e.t_end for e in new_bag.episodes] == [33393]
    episodes = read_episodes(old_bag)
    assert [episode.complete for episode in episodes.episodes] == [True] and episodes.lost_messages() == 0
    assert orders_from_bag(episodes.files[0]).sha256 == load_orders("LM").sha256  # its replay data
    for agent in AgentId:
        a, b = old.agent(agent), new_bag.agent(agent)
        for field in ("k", "frame", "actor_input", "mask", "action", "global_state", "reward_illr", "reward_cdic"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{agent.name} {field}")
        assert a.policy.tolist() == b.policy.tolist()


@pytest.mark.parametrize("name", OLD_BAGS)
def test_inspect_bag_reads_an_old_bag_as_complete(name: str) -> None:
    done = subprocess.run(["bash", str(ROOT / "scripts" / "inspect_bag.sh"), str(BAGS / name)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "complete" in done.stdout and "INCOMPLETE" not in done.stdout

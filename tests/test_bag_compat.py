"""A bag written before the current wire version still reads: tests/data/bags/wire_v1_lm_seed5 was written by
collect.sh at 441543e (wire version 1: policy_info without the run id), one LM episode of F3-P7-R4-S2, seed 5."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AgentId
from aope_sim_node.recording.bag_episodes import orders_from_bag, read_episodes
from aope_sim_node.sim.orders import load_orders
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import read_dataset

ROOT = Path(__file__).resolve().parents[1]
OLD_BAG = ROOT / "tests" / "data" / "bags" / "wire_v1_lm_seed5"


def test_a_version_1_bag_gives_the_transitions_of_a_new_one(tmp_path: Path) -> None:
    with Collector(CollectorConfig(orders="LM")) as collector:
        collector.collect(resolve("F3-P7-R4-S2", load_orders("LM")), [5], tmp_path / "new")
    old, new = read_dataset(OLD_BAG), read_dataset(tmp_path / "new")
    assert [e.t_end for e in old.episodes] == [e.t_end for e in new.episodes] == [33393]
    assert orders_from_bag(read_episodes(OLD_BAG).files[0]).sha256 == load_orders("LM").sha256  # its replay data
    for agent in AgentId:
        a, b = old.agent(agent), new.agent(agent)
        for field in ("k", "frame", "actor_input", "mask", "action", "global_state", "reward_illr", "reward_cdic"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{agent.name} {field}")
        assert a.policy.tolist() == b.policy.tolist()


def test_inspect_bag_reads_a_version_1_bag_as_complete() -> None:
    done = subprocess.run(["bash", str(ROOT / "scripts" / "inspect_bag.sh"), str(OLD_BAG)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "complete" in done.stdout and "INCOMPLETE" not in done.stdout

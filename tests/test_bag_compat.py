"""Every bag format written so far still reads, each from a fixture of one episode (seed 5, F3-P7-R4-S2), whose
transitions equal those of a headless collection on the order data the fixture carries:

- wire_v1_lm_seed5: collect.sh at 441543e (wire version 1: policy_info without the run id), an LM episode;
- wire_v2_replay_at_end_seed5: launch.sh --record at 207ee21, before the crash-safe bags (tracker 16): the order
  data and the replay record at the end of the file, an episode's messages in arrival order;
- wire_v2_replay_at_start_seed5: launch.sh --record at cb4a81c, after them: the order data and a first replay record
  at the file's start, each episode's start before its other messages, a fuller replay record at the end;
- wire_v3_seed5: launch.sh --record at cb39ebf (wire version 3: decision_applied with its fallback, without the tick
  it was applied at).

The version-2 and -3 fixtures run on a tiny user order set (4 shipments of 3 types, t_ofs 1 ksec; its files are the
bags' attachments), which keeps them small."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AgentId
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.replay_data import REPLAY_METADATA, orders_from_bag
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import read_dataset

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "tests" / "data" / "bags"
OLD_BAGS = {"wire_v1_lm_seed5": 33393, "wire_v2_replay_at_end_seed5": 3090, "wire_v2_replay_at_start_seed5": 3090,
            "wire_v3_seed5": 3090}
"""fixture → its episode's t_end"""


@pytest.mark.parametrize("name", OLD_BAGS)
def test_an_old_bag_gives_the_transitions_of_a_new_one(name: str, tmp_path: Path) -> None:
    old_bag = BAGS / name
    episodes = read_episodes(old_bag)
    assert [episode.complete for episode in episodes.episodes] == [True] and episodes.lost_messages() == 0
    file = episodes.files[0]
    orders = orders_from_bag(file)  # its replay data, checked against the sha256 it names
    (tmp_path / "orders.csv").write_text(orders.csv_text())
    (tmp_path / "locations.csv").write_text(orders.locations_text())
    config = CollectorConfig(orders=str(tmp_path / "orders.csv"), locations=str(tmp_path / "locations.csv"),
                             t_ofs=float(file.metadata[REPLAY_METADATA]["t_ofs"]))
    with Collector(config) as collector:
        collector.collect(resolve("F3-P7-R4-S2", collector.orders), [5], tmp_path / "new")
    old, new = read_dataset(old_bag), read_dataset(tmp_path / "new")
    assert [e.t_end for e in old.episodes] == [e.t_end for e in new.episodes] == [OLD_BAGS[name]]
    for agent in AgentId:
        a, b = old.agent(agent), new.agent(agent)
        for field in ("k", "frame", "actor_input", "mask", "action", "global_state", "reward_illr", "reward_cdic"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{agent.name} {field}")
        assert a.policy.tolist() == b.policy.tolist()
    # every applied decision of these lockstep recordings was the agent's own answer, applied at its request's tick
    # (what versions 1 to 3 read as: applied_frame = frame); the collector writes version 4's
    assert set(old.joint.fallback.tolist()) == set(new.joint.fallback.tolist()) == {"none"}
    for bag in (episodes, read_episodes(tmp_path / "new")):
        assert bag.applied is not None and len(bag.applied) > 0
        np.testing.assert_array_equal(bag.applied.applied_frame, bag.applied.frame)


@pytest.mark.parametrize("name", OLD_BAGS)
def test_inspect_bag_reads_an_old_bag_as_complete(name: str) -> None:
    done = subprocess.run(["bash", str(ROOT / "scripts" / "inspect_bag.sh"), str(BAGS / name)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "complete" in done.stdout and "INCOMPLETE" not in done.stdout

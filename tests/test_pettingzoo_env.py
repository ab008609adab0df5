"""The PettingZoo AEC environment (aope_trainer/envs/pettingzoo.py): PettingZoo's own api_test and seed_test, random:N
episodes against evaluate.sh's, and observations, states and §15 rewards against a Simulator driven directly."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, seed_test

from aope_agents.policies.basic import RandomPolicy
from aope_agents.policies.registry import resolve
from aope_agents.rollout.episode import run_episode
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.contract import InvalidActionError
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.simulator import Simulator
from aope_trainer.data.rewards import illr_rewards, terminal_reward
from aope_trainer.envs.pettingzoo import env, turn_request
from aope_trainer.evaluation.evaluate import evaluate
from aope_sim_node.viz.frame import frame_model
from aope_trainer.render.scene import draw

ADVISORY_WARNINGS = (
    "We recommend agents to be named in the format",
    "Agents have different observation space sizes",
    "Agents have different action space sizes",
    "Observations are different shapes",
    "Observation numpy array is all zeros.",
    "Agent's minimum observation space value is -infinity",
    "Agent's maximum observation space value is infinity",
)
"""api_test's style advice that our agents knowingly differ from: the paper's names, per-agent sizes, unbounded
inputs, and the zeros a terminated agent observes (its turn is over; the live turns' observations are checked
against the simulator below). Any other warning (NaN, non-0/1 mask, all-zero mask, ...) fails the test."""


@pytest.mark.parametrize("orders", ["LM", "HM"])
def test_pettingzoo_api_and_seed_tests_pass(orders: str) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        api_test(env(orders, reward="local"), num_cycles=400)  # 1600 turns: past an episode's end (~600 decisions)
        seed_test(lambda: env(orders, reward="global"), num_cycles=100)
    unexpected = {str(w.message) for w in caught} - {str(w.message) for w in caught
                                                     if any(str(w.message).startswith(a) for a in ADVISORY_WARNINGS)}
    assert not unexpected


@pytest.mark.parametrize("orders_name", ["LM", "HM"])
def test_random_loop_gives_evaluate_makespans(orders_name: str, request: pytest.FixtureRequest) -> None:
    """Our random:N draws over the AEC loop end the episodes of `evaluate --policy random:N` (the compiled core's
    own random policy) with the same makespans and decision counts, on 16 seeds."""
    orders = request.getfixturevalue(orders_name.lower())
    seeds = list(range(101, 117))
    expected = evaluate(orders, "random:3", seeds, jobs=1, progress=False)
    warehouse = env(orders)
    policy = RandomPolicy(3)
    ends = []
    for seed in seeds:
        warehouse.reset(seed=seed)
        for agent in warehouse.agent_iter():
            observation, _, terminated, _, info = warehouse.last()
            if terminated and agent == "FR":
                ends.append((info["makespan_s"], {a: warehouse.infos[a]["decisions"] for a in AGENT_NAMES}))
            warehouse.step(None if terminated else policy.act(turn_request(agent, observation, info))[0])
    assert ends == [(end.makespan_s, end.decisions) for end in expected]


@pytest.mark.parametrize("reward", ["local", "global"])
def test_turns_observations_state_and_rewards_match_the_simulator(lm: OrderSet, reward: str) -> None:
    """Each turn is the simulator's pending decision (agent, k, frame, conveyor, mask, actor input, CDSC state), and
    each agent's rewards, the one reaching it at each turn after its first and the one at termination, are the §15
    rewards of its decisions computed from the whole episode."""
    seed = 7
    decisions: list[tuple] = []
    sim = Simulator(lm)

    def record(request, action, _log_prob):  # the direct path: what the simulator asked, and the answer
        decisions.append((AGENT_NAMES[request.agent], request.k, request.frame, request.conveyor, request.mask.copy(),
                          sim.actor_input().astype(np.float32), sim.global_state().astype(np.float32), action))

    end = run_episode(sim, resolve("random:1", lm), seed, on_decision=record)
    warehouse = env(lm, reward=reward)
    warehouse.reset(seed=seed)
    received: dict[str, list[float]] = {name: [] for name in AGENT_NAMES}
    seen: set[str] = set()
    turns = iter(decisions)
    for agent in warehouse.agent_iter():
        observation, cumulative, terminated, _, info = warehouse.last()
        if terminated:
            received[agent].append(cumulative)
            warehouse.step(None)
            continue
        name, k, frame, conveyor, mask, actor_input, state, action = next(turns)
        assert (agent, info["k"], info["frame"], info["conveyor"]) == (name, k, frame, conveyor)
        np.testing.assert_array_equal(observation["action_mask"], mask)
        np.testing.assert_array_equal(observation["observation"], actor_input)
        np.testing.assert_array_equal(warehouse.state(), state)
        if agent in seen:  # from its second turn on, an agent receives its previous decision's reward
            received[agent].append(cumulative)
        seen.add(agent)
        warehouse.step(action)
    assert next(turns, None) is None
    for agent in AgentId:
        frames = [d[2] for d in decisions if d[0] == agent.name]
        expected = (illr_rewards(agent, np.array(frames), end.t_end) if reward == "local"
                    else [0.0] * (len(frames) - 1) + [terminal_reward(end.t_end, lm.t_ofs)])
        np.testing.assert_allclose(received[agent.name], expected, rtol=0, atol=1e-12, err_msg=agent.name)


def test_only_the_deciding_agent_observes_and_reset_continues_the_seeds(lm: OrderSet) -> None:
    warehouse = env(lm)
    warehouse.reset(seed=41)
    others = [name for name in AGENT_NAMES if name != warehouse.agent_selection]
    for name in others:
        blank = warehouse.observe(name)
        assert not blank["observation"].any() and not blank["action_mask"].any()
    assert warehouse.observe(warehouse.agent_selection)["action_mask"].any()
    assert warehouse.observation_space("PC") is warehouse.observation_space("PC")
    warehouse.reset()
    assert warehouse.infos[warehouse.agent_selection]["seed"] == 42


def test_bad_input_is_refused_with_its_name(lm: OrderSet) -> None:
    with pytest.raises(ValueError, match="reward='ILLR'"):
        env(lm, reward="ILLR")
    with pytest.raises(ValueError, match="render_mode='human'"):
        env(lm, render_mode="human")
    warehouse = env(lm)
    warehouse.reset(seed=3)
    mask = warehouse.observe("FR")["action_mask"]
    illegal = int(np.flatnonzero(mask == 0)[0]) if (mask == 0).any() else mask.size
    with pytest.raises(InvalidActionError):
        warehouse.step(illegal)
    with pytest.raises(ValueError, match=re.escape("FR: step(None) is only for a terminated agent")):
        warehouse.step(None)
    assert (warehouse.agent_selection, warehouse.infos["FR"]["k"]) == ("FR", 0)  # nothing changed
    warehouse.step(int(np.flatnonzero(mask)[0]))
    assert warehouse.infos[warehouse.agent_selection]["k"] == 1


def test_rgb_array_is_the_renderers_frame_of_the_pending_decision(lm: OrderSet) -> None:
    """render() draws what render.sh draws for the same state: an independent Simulator, given the same actions."""
    warehouse, reference = env(lm, render_mode="rgb_array"), Simulator(lm)
    warehouse.reset(seed=5)
    request = reference.reset(5)
    first = warehouse.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    for _ in range(200):
        action = int(np.flatnonzero(warehouse.observe(warehouse.agent_selection)["action_mask"])[0])
        warehouse.step(action)
        request = reference.step(action)
    expected = np.asarray(draw(frame_model(reference.snapshot(), lm, ("env",) * 4)).convert("RGB"))
    frame = warehouse.render()
    assert np.array_equal(frame, expected) and not np.array_equal(frame, first)
    assert request.agent == AGENT_NAMES.index(warehouse.agent_selection)
    plain = env(lm)
    plain.reset(seed=5)
    assert plain.render() is None

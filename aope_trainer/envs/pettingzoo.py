"""The warehouse as a PettingZoo AEC environment (`aope_v0`): FR, PC, PR1 and PR2 take turns over the simulator.

    from aope_trainer.envs.pettingzoo import env
    warehouse = env(orders="LM", reward="local")
    warehouse.reset(seed=1)
    for agent in warehouse.agent_iter():
        observation, reward, terminated, truncated, info = warehouse.last()
        warehouse.step(None if terminated else warehouse.action_space(agent).sample(observation["action_mask"]))

  agents        "FR", "PC", "PR1", "PR2". agent_selection is the agent of the simulator's pending decision, so the
                agents take turns in the simulator's decision order (FR's four reset decisions first).
  actions       Discrete(n): FR n_ship, PC n_type, PR1 3, PR2 4 (LM 42 / 16 / 3 / 4, HM 41 / 95 / 3 / 4).
  observations  {"observation": the actor input of §14 (obs ++ mask ++ frame/5e4) as float32, "action_mask": int8
                0/1}. An agent whose turn it is not sees zeros in both: the simulator builds inputs only for the
                pending decision.
  state()       the CDSC critic state of §14.5 for the pending decision, float32 (242 values LM, 320 HM).
  rewards       "global": R_g of §15.2 on each agent's last decision, 0 on the others (ILGR / CDIC); "local":
                ILLR of §15.3 with its FR quirk. An agent's reward for a decision reaches it at its next turn (in
                last()), the reward for its last decision at termination. Unscaled: §15.4's × 100/n_i needs the
                agent's decision count n_i, known only at the end, when infos[agent]["decisions"] carries it.
  infos         {"seed", "k", "frame", "conveyor"} of the agent's pending or latest decision ({} before its
                first; conveyor: PC's deciding one, −1 for the others); at termination also "t_end" (ticks),
                "makespan_s" and "decisions" (that agent's n_i).
  episode end   every agent terminates at once, when the simulator reports the episode's end; no truncation.
  seeds         reset(seed) runs episode `seed` (as evaluate.sh's seeds) and seeds each agent's action and
                observation space with seed + its index; reset() runs the previous episode's seed + 1, or a seed
                from OS entropy if there was none.

Versions: aope_v0, the first.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from pettingzoo import AECEnv
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from aope_agents.policies.policy import PolicyRequest
from aope_interfaces_py.agents import AGENT_NAMES, N_RESET_DECISIONS, AgentId
from aope_sim_node.sim.contract import SEED_LIMIT, DecisionRequest, EpisodeEnd
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.viz.frame import frame_model
from aope_trainer.data.rewards import illr_rewards, terminal_reward
from aope_trainer.render.scene import draw

__all__ = ["REWARD_SETTINGS", "WarehouseEnv", "env", "turn_request"]

REWARD_SETTINGS = ("global", "local")
"""§15.2 (ILGR / CDIC) and §15.3 (ILLR)."""


def env(orders: str | OrderSet = "LM", reward: str = "global",
        render_mode: str | None = None) -> OrderEnforcingWrapper:
    """The environment, wrapped so that step() or observe() before reset() raises a clear error. An illegal action
    raises the simulator's InvalidActionError, naming it, and leaves the episode as it was."""
    return OrderEnforcingWrapper(WarehouseEnv(orders, reward, render_mode))


def turn_request(agent: str, observation: dict[str, np.ndarray], info: dict[str, Any]) -> PolicyRequest:
    """A live turn as our policies see a decision, so that any of them plays the environment: random:N draws the
    same actions as in evaluate.sh (keyed by seed, agent and k). The actor input is the observation's float32
    copy, so a learned policy's probabilities may differ from the headless ones in the last bits."""
    return PolicyRequest(seed=info["seed"], k=info["k"], agent=AgentId[agent], conveyor=info["conveyor"],
                         frame=info["frame"], mask=observation["action_mask"],
                         actor_input=observation["observation"].astype(np.float64))


class _RewardRule:
    """Hands out one agent's §15 rewards: each decision's reward once the agent's next decision (or the end) fixes
    it. `reward` is "global" or "local"."""

    def __init__(self, reward: str, t_ofs: float) -> None:
        self.local = reward == "local"
        self.t_ofs = t_ofs
        self.frames: dict[AgentId, list[int]] = {}

    def start(self) -> None:
        self.frames = {agent: [] for agent in AgentId}

    def turn(self, agent: AgentId, frame: int) -> float | None:
        """A decision of `agent` at `frame` is pending: the reward of its previous decision (None if it had none)."""
        frames = self.frames[agent]
        frames.append(frame)
        if len(frames) < 2:
            return None
        if not self.local:
            return 0.0
        # the episode's own rule over the decisions so far, as if the episode ended at this frame: the previous
        # decision's reward is already final (its next decision is the pending one). It depends only on the
        # reset decisions (FR's quirk) and the last two, so that window keeps each turn's cost constant.
        window = frames if len(frames) <= N_RESET_DECISIONS + 2 else frames[:N_RESET_DECISIONS] + frames[-2:]
        return float(illr_rewards(agent, np.array(window), frame)[-2])

    def end(self, agent: AgentId, t_end: int) -> float:
        """The reward of `agent`'s last decision in an episode that ended at t_end."""
        frames = self.frames[agent]
        if not frames:
            return 0.0
        if not self.local:
            return terminal_reward(t_end, self.t_ofs)
        return float(illr_rewards(agent, np.array(frames), t_end)[-1])


class WarehouseEnv(AECEnv[str, dict[str, np.ndarray], int]):
    """The raw AEC environment; `env()` wraps it. See the module docstring for its spaces, rewards and infos."""

    metadata = {"name": "aope_v0", "render_modes": ["rgb_array"], "is_parallelizable": False}

    def __init__(self, orders: str | OrderSet = "LM", reward: str = "global", render_mode: str | None = None) -> None:
        if reward not in REWARD_SETTINGS:
            raise ValueError(f"reward={reward!r}: expected one of {', '.join(map(repr, REWARD_SETTINGS))}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}: expected None or 'rgb_array'")
        super().__init__()
        self.render_mode = render_mode
        self.orders = load_orders(orders) if isinstance(orders, str) else orders
        self._sim = Simulator(self.orders)
        dims = self._sim.dims
        self.possible_agents = list(AGENT_NAMES)
        self.action_spaces = {name: gymnasium.spaces.Discrete(dims.n_actions[agent])
                              for agent, name in zip(AgentId, AGENT_NAMES, strict=True)}
        self.observation_spaces = {
            name: gymnasium.spaces.Dict({
                "observation": gymnasium.spaces.Box(-np.inf, np.inf, (dims.actor_input[agent],), np.float32),
                "action_mask": gymnasium.spaces.Box(0, 1, (dims.n_actions[agent],), np.int8),
            }) for agent, name in zip(AgentId, AGENT_NAMES, strict=True)}
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (dims.global_state,), np.float32)
        self._blank = {name: {key: _read_only(np.zeros(box.shape, box.dtype)) for key, box in space.items()}
                       for name, space in self.observation_spaces.items()}
        self._rewards = _RewardRule(reward, self.orders.t_ofs)
        self._next_seed: int | None = None
        self._observation: dict[str, np.ndarray] | None = None
        """the pending decision's observation, built on the first observe()"""

    def observation_space(self, agent: str) -> gymnasium.spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        """Start episode `seed` (see the module docstring for seed=None); `options` are not used."""
        given = seed is not None
        if seed is None:
            seed = (self._next_seed if self._next_seed is not None
                    else int(np.random.SeedSequence().entropy) % SEED_LIMIT)
        request = self._sim.reset(seed)  # checks the seed's range before anything else changes
        if given:
            for index, name in enumerate(self.possible_agents):
                self.action_spaces[name].seed(seed + index)
                self.observation_spaces[name].seed(seed + index)
        self._next_seed = (request.seed + 1) % SEED_LIMIT
        self.agents = list(self.possible_agents)
        self.rewards = {name: 0.0 for name in self.agents}
        self._cumulative_rewards = {name: 0.0 for name in self.agents}
        self.terminations = {name: False for name in self.agents}
        self.truncations = {name: False for name in self.agents}
        self.infos = {name: {} for name in self.agents}
        self._rewards.start()
        self._begin_turn(request)

    def step(self, action: int | None) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        if action is None:
            raise ValueError(f"{agent}: step(None) is only for a terminated agent; {agent} has a decision pending")
        outcome = self._sim.step(action)  # an illegal action raises here, before anything changes
        self._cumulative_rewards[agent] = 0.0
        self._clear_rewards()
        if isinstance(outcome, DecisionRequest):
            self._begin_turn(outcome)
        else:
            self._end(outcome)
        self._accumulate_rewards()

    def observe(self, agent: str) -> dict[str, np.ndarray]:
        if agent != self.agent_selection or self._sim.pending is None:
            return self._blank[agent]
        if self._observation is None:
            self._observation = {"observation": self._sim.actor_input().astype(np.float32),
                                 "action_mask": self._sim.pending.mask}
        return self._observation

    def state(self) -> np.ndarray:
        """The pending decision's CDSC state; after the end the simulator's StepOrderError says there is none."""
        return self._sim.global_state().astype(np.float32)

    def render(self) -> np.ndarray | None:
        """With render_mode "rgb_array", the warehouse at the pending decision as render.sh draws it (uint8, H × W
        × 3; the agents' labels are "env": the environment does not know who acts); else None."""
        if self.render_mode is None:
            return None
        model = frame_model(self._sim.snapshot(), self.orders, ("env",) * len(AGENT_NAMES))
        return np.asarray(draw(model).convert("RGB"))

    def close(self) -> None:
        """Nothing to release: the simulator lives in this process."""

    def _begin_turn(self, request: DecisionRequest) -> None:
        name = AGENT_NAMES[request.agent]
        self.agent_selection = name
        self._observation = None
        self.infos[name] = {"seed": request.seed, "k": request.k, "frame": request.frame,
                            "conveyor": request.conveyor}
        previous = self._rewards.turn(request.agent, request.frame)
        if previous is not None:
            self.rewards[name] = previous

    def _end(self, end: EpisodeEnd) -> None:
        for agent, name in zip(AgentId, AGENT_NAMES, strict=True):
            self.rewards[name] = self._rewards.end(agent, end.t_end)
            self.terminations[name] = True
            self.infos[name] = {**self.infos[name], "t_end": end.t_end, "makespan_s": end.makespan_s,
                                "decisions": end.decisions[name]}
        self.agent_selection = self.agents[0]


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array

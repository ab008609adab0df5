"""What rendering takes from a bag, and the re-simulation of a recorded episode that checks every decision.

`replay_inputs` is the one place that knows where a bag keeps what re-simulating needs (today: the order data
attached at the bag's start by the recorders and the collector, the seeds and applied decisions in the messages,
read by bag_episodes.read_episodes). `simulate` runs one episode with status events on and a snapshot at every
decision, either replaying a recording (each step checked against it) or asking a policy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aope_agents.policies.registry import JointPolicy
from aope_agents.rollout.episode import policy_request
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.replay_data import orders_from_bag
from aope_sim_node.recording.errors import BagError
from aope_sim_node.sim.contract import DecisionRequest, EpisodeEnd, InvalidActionError
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.simulator import Simulator

__all__ = ["RecordedEpisode", "ReplayMismatchError", "SimulatedEpisode", "replay_inputs", "simulate",
           "simulate_policy", "simulate_recorded"]


class ReplayMismatchError(ValueError):
    """The re-simulation of a recorded episode does not give what the bag holds."""


@dataclass(frozen=True)
class RecordedEpisode:
    """One recorded episode, as re-simulating it needs it: its seed and its applied decisions in k order."""

    number: int
    """i of `episode i/N`: 1-based position among the bag's episodes in (run, episode, seed) order"""
    count: int
    """N"""
    seed: int
    t_end: int
    agent: np.ndarray
    conveyor: np.ndarray
    frame: np.ndarray
    action: np.ndarray
    policy: np.ndarray
    """object [n]: the policy id that answered each decision"""
    global_state: np.ndarray
    """float64 [n, G]: the critic state before each decision, as the recording's simulator built it"""

    @property
    def name(self) -> str:
        return f"episode {self.number}/{self.count} seed {self.seed}"


def replay_inputs(bag_path: str | Path, salvage: bool = False) -> tuple[OrderSet, list[RecordedEpisode]]:
    """The order data and the complete episodes of a bag (directory or .mcap file; `salvage`: of a bag cut short,
    the episodes that ended before the damage), numbered among all its episodes; an episode recorded on other
    order data than the attached one is refused. The one reader of a bag's replay data: re-point it here when the
    bag layout moves."""
    bag = read_episodes(bag_path, salvage=salvage, skip_answers=True)
    with_orders = [file for file in bag.files if file.attachments]
    if not with_orders:
        raise BagError(f"{bag_path}: no order data attached: this bag cannot be re-simulated")
    orders = orders_from_bag(with_orders[0])
    episodes = []
    for number, record in enumerate(bag.episodes, 1):
        if not record.complete or record.applied is None or record.end is None:
            continue
        if record.start is not None and record.start.orders_sha256 != orders.sha256:
            raise BagError(f"{bag_path}: episode {number}/{len(bag.episodes)} seed {record.seed} ran on orders "
                           f"{record.start.orders} (sha256 {record.start.orders_sha256[:12]}), the bag's order data "
                           f"is {orders.name} (sha256 {orders.sha256[:12]})")
        applied = record.applied
        episodes.append(RecordedEpisode(
            number=number, count=len(bag.episodes), seed=record.seed, t_end=record.end.t_end, agent=applied.agent,
            conveyor=applied.conveyor, frame=applied.frame, action=applied.action, policy=applied.policy,
            global_state=applied.global_state))
    return orders, episodes


@dataclass
class SimulatedEpisode:
    """One episode re-simulated for drawing."""

    seed: int
    t_end: int
    snapshots: list[dict]
    """Simulator.snapshot() at each decision (k order), then at the end"""
    labels: list[tuple[str, ...]]
    """per snapshot, each agent's policy id (FR, PC, PR1, PR2) answering at that tick"""
    events: list[tuple[int, str, int, str, str]]
    """the status events (Simulator.drain_events) of the whole episode"""


Chooser = Callable[[Simulator, DecisionRequest], tuple[int, str]]
"""(action, policy id) for the pending request"""


def simulate(orders: OrderSet, seed: int, choose: Chooser, on_step: Callable[[], None] | None = None
             ) -> SimulatedEpisode:
    """Run one episode with status events on, taking a snapshot at every decision and at the end."""
    sim = Simulator(orders)
    sim.record_events(True)
    snapshots: list[dict] = []
    chosen: list[tuple[int, str]] = []
    request: DecisionRequest | EpisodeEnd = sim.reset(seed)
    while isinstance(request, DecisionRequest):
        snapshots.append(sim.snapshot())
        action, policy_id = choose(sim, request)
        chosen.append((int(request.agent), policy_id))
        try:
            request = sim.step(action)
        except InvalidActionError as error:
            raise ReplayMismatchError(f"decision k={len(chosen) - 1}: {error}") from None
        if on_step is not None:
            on_step()
    snapshots.append(sim.snapshot())
    return SimulatedEpisode(seed, request.t_end, snapshots, _labels(chosen), sim.drain_events())


def _labels(chosen: list[tuple[int, str]]) -> list[tuple[str, ...]]:
    """Each agent's policy id per snapshot: that of its latest decision up to this one, before its first decision
    the id of its first (the policy announced for it), after the last decision the ids of the last."""
    first = {agent: policy for agent, policy in reversed(chosen)}
    current = [first.get(agent, "") for agent in AgentId]
    labels = []
    for agent, policy in chosen:
        current[agent] = policy
        labels.append(tuple(current))
    labels.append(tuple(current))
    return labels


def simulate_policy(orders: OrderSet, policy: JointPolicy, seed: int,
                    on_step: Callable[[], None] | None = None) -> SimulatedEpisode:
    """A headless episode of `policy` (the same episode evaluate.sh runs for this seed)."""
    ids = [policy[agent].policy_id for agent in AgentId]

    def choose(sim: Simulator, request: DecisionRequest) -> tuple[int, str]:
        agent_policy = policy[request.agent]
        action, _ = agent_policy.act(policy_request(sim, request, agent_policy.needs_actor_input,
                                                    agent_policy.needs_rule_features))
        return action, ids[request.agent]

    return simulate(orders, seed, choose, on_step)


def simulate_recorded(orders: OrderSet, episode: RecordedEpisode,
                      on_step: Callable[[], None] | None = None) -> SimulatedEpisode:
    """Re-simulate a recorded episode with its recorded actions. Before each step the pending request (agent,
    conveyor, frame) and its critic state must equal the recorded ones, and the episode must end when and where
    the recording does; else ReplayMismatchError naming the first decision that differs."""
    n = len(episode.action)

    def choose(sim: Simulator, request: DecisionRequest) -> tuple[int, str]:
        k = request.k
        where = f"{episode.name}: decision k={k}"
        if k >= n:
            raise ReplayMismatchError(f"{where} ({request.agent.name}, tick {request.frame}): the re-simulation asks "
                                      f"for more decisions than the {n} recorded{_after(episode, k)}")
        recorded = (AGENT_NAMES[episode.agent[k]], int(episode.conveyor[k]), int(episode.frame[k]))
        simulated = (request.agent.name, request.conveyor, request.frame)
        if recorded != simulated:
            raise ReplayMismatchError(f"{where} differs: recorded {_request_text(*recorded)}, re-simulated "
                                      f"{_request_text(*simulated)}{_after(episode, k)}")
        state = sim.global_state()
        if not np.array_equal(state, episode.global_state[k]):
            index = int(np.flatnonzero(state != episode.global_state[k])[0])
            raise ReplayMismatchError(f"{where} ({_request_text(*simulated)}) differs: critic state value {index} is "
                                      f"{float(episode.global_state[k][index])!r} in the bag, {float(state[index])!r} "
                                      f"re-simulated"
                                      f"{_after(episode, k)}")
        return int(episode.action[k]), str(episode.policy[k])

    result = simulate(orders, episode.seed, choose, on_step)
    if len(result.labels) - 1 != n or result.t_end != episode.t_end:
        raise ReplayMismatchError(f"{episode.name}: the re-simulation ends at tick {result.t_end} after "
                                  f"{len(result.labels) - 1} decisions, the recording at tick {episode.t_end} after "
                                  f"{n}{_after(episode, len(result.labels) - 1)}")
    return result


def _request_text(agent: str, conveyor: int, frame: int) -> str:
    return f"{agent}{f' conveyor {conveyor}' if conveyor >= 0 else ''} at tick {frame}"


def _after(episode: RecordedEpisode, k: int) -> str:
    """Where the difference comes from: the recorded actions before decision k were applied as recorded."""
    if k == 0:
        return ""
    return (f" (after the recorded action {int(episode.action[k - 1])} of decision k={k - 1}, "
            f"{AGENT_NAMES[episode.agent[k - 1]]}; the bag's actions do not give its own episode)")

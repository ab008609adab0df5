"""Deferred decisions in the compiled core (Sim.run_until / decide): the world runs on while one unit waits for its
controller, that unit idle; with nothing deferred the new entry points give the reference episodes exactly."""

from __future__ import annotations

import numpy as np
import pytest

from aope_interfaces_py.agents import AgentId
from aope_sim_node.sim.contract import DecisionRequest, EpisodeEnd, InvalidActionError, StepOrderError
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import Simulator
from conftest import TRACE_FILES, read_trace


def lowest(request: DecisionRequest) -> int:
    return int(np.flatnonzero(request.mask)[0])


def test_decide_then_resume_replays_a_reference_trace() -> None:
    """With nothing deferred, decide() + resume() is step(): the original's decisions, frames and end exactly."""
    header, decisions, end = read_trace(TRACE_FILES[0])
    sim = Simulator(load_orders(header["dataset"]), "cpp")
    request = sim.reset(header["seed"])
    for line in decisions:
        assert isinstance(request, DecisionRequest)
        assert (request.k, request.agent_name, request.frame) == (line["k"], line["agent"], line["frame"])
        if sim.tick == 0:  # the four reset decisions come before sim time starts
            request = sim.step(line["action"])
        else:
            sim.decide(request.agent, line["action"])
            assert sim.pending is None
            request = sim.resume()
    assert isinstance(request, EpisodeEnd) and request.t_end == end["t_end"]


def run_with_pr1_waiting(wait_ticks: int) -> tuple[EpisodeEnd, list[tuple], DecisionRequest, int, list[int]]:
    """LM seed 1, lowest valid action; PR1's first decision after tick 5000 is answered wait_ticks late, the
    others at once. (end, status events, the held request, the tick it was applied at, ks answered meanwhile)."""
    sim = Simulator(load_orders("LM"), "cpp")
    sim.record_events(True)
    request = sim.reset(1)
    held: DecisionRequest | None = None
    applied_at, meanwhile = -1, []
    while isinstance(request, DecisionRequest):
        if held is None and request.agent == AgentId.PR1 and request.frame > 5000:
            held, last_tick = request, sim.tick + wait_ticks - 1
            request = sim.run_until(last_tick)
            while isinstance(request, DecisionRequest):  # others' requests come in and are answered meanwhile
                meanwhile.append(request.k)
                sim.decide(request.agent, lowest(request))
                request = sim.run_until(last_tick)
            assert request is None and sim.deferred() == {AgentId.PR1: (held.k, held.frame)}
            applied_at = sim.tick
            sim.decide(AgentId.PR1, lowest(held))
            request = sim.resume()
            continue
        request = sim.step(lowest(request))
    assert isinstance(request, EpisodeEnd) and held is not None
    return request, sim.drain_events(), held, applied_at, meanwhile


def test_a_late_controller_costs_sim_time_and_its_unit_waits() -> None:
    wait = 1000
    end, events, held, applied_at, meanwhile = run_with_pr1_waiting(wait)
    on_time, *_ = run_with_pr1_waiting(0)
    assert on_time.t_end == 51189  # §12: answered at once, the reference episode
    assert applied_at == held.frame + wait
    assert end.t_end > on_time.t_end  # PR1 is the bottleneck: its wait shows in the makespan
    assert end.decisions == on_time.decisions | {"PC": end.decisions["PC"]}  # one decision per item still
    pr1 = [(tick, status, reason) for tick, process, _, status, reason in events if process == "PR1"]
    assert (held.frame, "waiting", "controller") in pr1
    after = [e for e in pr1 if e[0] > held.frame][0]
    assert after[0] == applied_at and after[1:] != ("waiting", "controller")  # it waited exactly that stretch
    others = {process for tick, process, _, _, _ in events if held.frame < tick < applied_at and process != "PR1"}
    assert "PR2" in others  # the rest of the warehouse worked on meanwhile
    assert meanwhile and min(meanwhile) > held.k  # later requests got later ks; the held one kept its own


def test_deferred_decisions_are_checked() -> None:
    sim = Simulator(load_orders("LM"), "cpp")
    request = sim.reset(1)
    with pytest.raises(StepOrderError, match="reset decisions"):
        sim.run_until(10)
    while request.agent != AgentId.PR1:
        request = sim.step(lowest(request))
    assert sim.run_until(sim.tick) is None  # tick 204 has run; nothing else is pending before 210
    bad = int(np.flatnonzero(request.mask == 0)[0]) if (request.mask == 0).any() else 3
    with pytest.raises(InvalidActionError, match="deferred"):
        sim.decide(AgentId.PR1, bad)
    assert AgentId.PR1 in sim.deferred()  # a refused action leaves it waiting
    with pytest.raises(StepOrderError, match="FR"):
        sim.decide(AgentId.FR, 0)
    with pytest.raises(StepOrderError, match="deferred"):
        sim.resume()


def run_with_every_answer_late(lag_ticks: int, seed: int = 2) -> tuple[EpisodeEnd, list[tuple[int, int, int]]]:
    """LM, lowest valid action: every decision after the reset ones is answered lag_ticks after its request's tick,
    several agents owing one at once. (end, (k, agent, frame) of the requests in the order they came)."""
    sim = Simulator(load_orders("LM"), "cpp")
    request = sim.reset(seed)
    owed: dict[AgentId, tuple[DecisionRequest, int]] = {}
    asked = []
    while not isinstance(request, EpisodeEnd):
        if isinstance(request, DecisionRequest):
            asked.append((request.k, int(request.agent), request.frame))
            if sim.tick == 0:
                request = sim.step(lowest(request))
                continue
            owed[request.agent] = (request, request.frame + lag_ticks)
        due = min(tick for _, tick in owed.values())
        for agent, (late, tick) in list(owed.items()):
            if tick <= sim.tick:
                sim.decide(agent, lowest(late))
                del owed[agent]
        if not owed:
            request = sim.resume()
        elif due > sim.tick:
            request = sim.run_until(due - 1)
        else:
            request = None
    assert not owed
    return request, asked


def test_every_answer_on_time_is_the_lockstep_episode() -> None:
    end, asked = run_with_every_answer_late(0)
    sim = Simulator(load_orders("LM"), "cpp")
    request, lockstep = sim.reset(2), []
    while isinstance(request, DecisionRequest):
        lockstep.append((request.k, int(request.agent), request.frame))
        request = sim.step(lowest(request))
    assert asked == lockstep and end == request


@pytest.mark.parametrize("lag", [1, 9, 120])
def test_every_answer_late_still_gives_a_whole_episode(lag: int) -> None:
    """Each agent's decisions stay one per shipment / item however late the answers (AOPE_SPEC.md §6.2, §10.3), and
    every request gets its own k."""
    end, asked = run_with_every_answer_late(lag)
    assert (end.decisions["FR"], end.decisions["PR1"], end.decisions["PR2"]) == (42, 201, 201)
    assert sorted(k for k, _, _ in asked) == list(range(len(asked))) == list(range(sum(end.decisions.values())))
    for agent in AgentId:
        frames = [frame for _, a, frame in asked if a == agent]
        assert frames == sorted(frames)  # each agent's own requests in order, one at a time

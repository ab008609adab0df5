"""The simulator's fallback and the scheduled swaps without ROS (issue 20 items 1 and 4): the fallback's checks and
states (aope_sim_node.episode.fallback), the compiled core playing a fallback decision, wire version 3's fallback
field read next to versions 1 and 2, late answers refused as stale, the swap schedule's parser and its policies on
both headless paths, and the launch's checks of --fallback and --swap-at before anything starts."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from aope_agents.policies.errors import PolicySpecError
from aope_agents.policies.registry import resolve
from aope_agents.policies.schedule import ScheduledPolicy, parse_swaps, with_swaps
from aope_agents.rollout.episode import run_vec_episodes
from aope_agents.rollout.headless import EpisodeRunner
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.param_fields import ConfigError
from aope_interfaces_py.topics import Topics
from aope_interfaces_py.wire_layout import layout_of as cdr_layout
from aope_sim_node.episode.answers import answer_refusal
from aope_sim_node.episode.fallback import DEADLINE, LOST, Fallback, FallbackGuard
from aope_sim_node.episode.ledger import EpisodeLedger
from aope_sim_node.sim.contract import DecisionRequest
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.simulator import Simulator, VecSimulator, run_builtin_episodes

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lm():  # type: ignore[no-untyped-def]
    return load_orders("LM")


def test_the_fallback_parameter_names_only_policies_the_core_plays() -> None:
    assert Fallback.from_parameters("", 200, 60) is None
    fallback = Fallback.from_parameters("F3,P7,R4,random:2", 150, 5)
    assert fallback is not None and fallback.policies == ("F3", "P7", "R4", "random:2")
    assert fallback.deadline_s == 0.15 and fallback.lost_after_s == 5
    with pytest.raises(ConfigError, match=r"one built-in policy per agent \(FR,PC,PR1,PR2\), got 'F3,P7'"):
        Fallback.from_parameters("F3,P7", 200, 60)
    with pytest.raises(ConfigError, match=r"PC's 'cdsc' is not a policy the compiled core plays"):
        Fallback.from_parameters("F3,cdsc,R4,S2", 200, 60)
    with pytest.raises(ConfigError, match=r"FR's 'P7' is not a policy"):  # a rule of another agent
        Fallback.from_parameters("P7,P7,R4,S2", 200, 60)


def test_an_agent_misses_deadlines_then_is_lost_until_it_is_heard_from() -> None:
    guard = FallbackGuard(Fallback(("F3", "P7", "R4", "S2"), 0.2, 1.0))
    assert not guard.lost(AgentId.PC, 0.0)
    assert guard.missed(AgentId.PC, 10.0) == DEADLINE
    assert guard.missed(AgentId.PC, 10.5) == DEADLINE and not guard.lost(AgentId.PC, 10.9)
    assert guard.missed(AgentId.PC, 11.0) == LOST and guard.lost(AgentId.PC, 11.2)
    assert not guard.lost(AgentId.FR, 11.2)
    guard.heard_from(AgentId.PC)  # an answer, even a late one, or an announcement
    assert not guard.lost(AgentId.PC, 20.0) and guard.missed(AgentId.PC, 20.0) == DEADLINE
    for reason in (DEADLINE, DEADLINE, LOST):
        guard.answered(AgentId.PC, reason)
    assert guard.fallback_counts == {"FR": 0, "PC": 3, "PR1": 0, "PR2": 0}
    assert guard.counts["PC"] == {"deadline": 2, "lost": 1, "rejected": 0}


def test_the_core_plays_a_fallback_decision_as_it_plays_whole_episodes(lm) -> None:  # type: ignore[no-untyped-def]
    specs = ("F3", "P7", "random:2", "last-valid")
    sim = Simulator(lm)
    step = sim.reset(9)
    while isinstance(step, DecisionRequest):
        step = sim.step(sim.builtin_action(specs[step.agent]))
    [whole] = run_builtin_episodes(lm, specs, [9])
    assert (step.t_end, step.decisions) == (whole.t_end, whole.decisions)
    sim.reset(9)
    with pytest.raises(ValueError, match="P7"):
        sim.builtin_action("P7")  # FR decides first: P7 is a rule of PC


def _applied(**changes: object) -> codec.DecisionAppliedMsg:
    fields = dict(run=3, episode=1, seed=5, k=7, agent=AgentId.PC, conveyor=2, frame=120, applied_frame=120, action=4,
                  log_prob=0.0, global_state=np.arange(5.0), policy="P7") | changes
    return codec.DecisionAppliedMsg(**fields)  # type: ignore[arg-type]


def _as_older_version(message: codec.DecisionAppliedMsg, version: int) -> bytes:
    """The CDR bytes of `message` as wire version 1, 2 or 3 wrote it: no applied_frame, before 3 no fallback."""
    dims, values = codec.layout_of(message), codec.values_of(message)
    column = next(stride for label, _, stride in dims if label == "applied_frame")
    dims = tuple((label, size, stride - (stride > column)) for label, size, stride in dims if label != "applied_frame")
    values = np.delete(values, column)
    values[0] = version
    return cdr_layout(dims if version == 3 else dims[:-1]).prefix + values.tobytes()


def test_wire_version_3_carries_the_fallback_and_versions_1_and_2_read_as_none() -> None:
    for fallback in ("none", "deadline", "lost", "rejected"):
        message = _applied(fallback=fallback)
        assert codec.decode_serialized(codec.encode_serialized(message), codec.DecisionAppliedMsg).fallback == fallback
        assert codec.layout_of(message)[-1] == (f"fallback={fallback}", 0, 16)  # after 16 values
    with pytest.raises(codec.CodecError, match="field 'fallback' must be one of"):
        _applied(fallback="late")
    for version in (1, 2):  # an applied decision as versions 1 and 2 wrote it: no fallback field
        old = codec.decode_serialized(_as_older_version(_applied(), version), codec.DecisionAppliedMsg)
        assert old.fallback == codec.FALLBACK_NONE and old.policy == "P7" and old.k == 7


def test_wire_version_4_carries_the_applied_tick_and_older_versions_read_it_as_the_request_tick() -> None:
    assert codec.WIRE_VERSION == 4
    message = _applied(applied_frame=1320, fallback="deadline")  # sim time ran on for 120 s while PC was late
    decoded = codec.decode_serialized(codec.encode_serialized(message), codec.DecisionAppliedMsg)
    assert (decoded.frame, decoded.applied_frame, decoded.fallback) == (120, 1320, "deadline")
    assert codec.decode(codec.encode(message), codec.DecisionAppliedMsg).applied_frame == 1320
    assert [label for label, _, _ in codec.layout_of(message)][8:11] == ["frame", "applied_frame", "action"]
    with pytest.raises(codec.CodecError, match=r"decision_applied message: field 'applied_frame' = 119 is outside "
                                               r"120\.\.inf"):
        _applied(applied_frame=119)  # applied before it was asked for
    with pytest.raises(codec.CodecError, match=r"decision_applied message: field 'applied_frame' must be an integer"):
        _applied(applied_frame=120.5)
    for version in (1, 2, 3):
        old = codec.decode_serialized(_as_older_version(message, version), codec.DecisionAppliedMsg)
        assert (old.frame, old.applied_frame, old.action, old.k) == (120, 120, 4, 7)
        assert old.fallback == ("deadline" if version == 3 else codec.FALLBACK_NONE)
        np.testing.assert_array_equal(old.global_state, message.global_state)


def test_the_episode_end_counts_fallbacks_per_agent_and_reason(lm) -> None:  # type: ignore[no-untyped-def]
    topics = Topics("")
    ledger = EpisodeLedger(topics, 1, 0, 5)
    ledger.fallback(AgentId.PC, DEADLINE)
    ledger.fallback(AgentId.PC, DEADLINE)
    ledger.fallback(AgentId.PR2, LOST)
    assert ledger.fallback_counts == {"FR": 0, "PC": 2, "PR1": 0, "PR2": 1}
    [end] = run_builtin_episodes(lm, ("F3", "P7", "R4", "S2"), [5])
    message = ledger.end_message(end)
    decoded = codec.decode_serialized(codec.encode_serialized(message), codec.EpisodeEndMsg)
    assert decoded.fallbacks == {"PC.deadline": 2, "PR2.lost": 1}
    assert codec.decode_serialized(codec.encode_serialized(EpisodeLedger(topics, 1, 0, 5).end_message(end)),
                                   codec.EpisodeEndMsg).fallbacks == {}
    with pytest.raises(codec.CodecError, match="keys are <agent>.<reason>"):
        codec.EpisodeEndMsg(**{**vars(message), "fallbacks": {"PC.late": 1}})


def test_a_late_answer_to_a_fallback_decision_is_stale_not_a_duplicate() -> None:
    answer = codec.ActionMsg(run=1, episode=0, seed=5, k=7, agent=AgentId.PC, action=1, log_prob=0.0, policy="P7")
    pending = DecisionRequest(5, 9, AgentId.PC, 0, 130, np.ones(16, np.int8))
    stale = answer_refusal(AgentId.PC, answer, 16, 1, (0, 5), 9, pending, answered_by_fallback={7})
    assert stale is not None and stale[0] == "stale" and "the fallback policy answered decision 7" in stale[1]
    duplicate = answer_refusal(AgentId.PC, answer, 16, 1, (0, 5), 9, pending, answered_by_fallback={8})
    assert duplicate is not None and duplicate[0] == "duplicate"


def test_the_swap_schedule_names_its_bad_part() -> None:
    swaps = parse_swaps(" 150:PC=random:2 ; 0.35:fr=F1;")
    assert [(s.time_s, s.agent, s.spec, s.frame) for s in swaps] == [(150.0, AgentId.PC, "random:2", 1500),
                                                                     (0.35, AgentId.FR, "F1", 4)]
    assert parse_swaps("") == () and parse_swaps(None) == ()
    for text, message in (("1:pc=P1;x:pc=P2", r"part 'x:pc=P2': TIME 'x' is not a number"),
                          ("1:robot=P2", r"part '1:robot=P2': AGENT 'robot' is not one of fr, pc, pr1, pr2"),
                          ("-1:pc=P2", r"part '-1:pc=P2': TIME '-1' must be"),
                          ("pc=P2", r"part 'pc=P2': no TIME: or AGENT="),
                          ("1:pc= ", r"part '1:pc=': SPEC is empty")):
        with pytest.raises(PolicySpecError, match=message):
            parse_swaps(text)


def test_a_swap_answers_from_its_frame_on_in_every_episode(lm) -> None:  # type: ignore[no-untyped-def]
    joint = with_swaps(resolve("F3-P7-R4-S2", lm), parse_swaps("100:pc=P2;200:pc=random:1;0:pr1=R1"), lm)
    pc = joint[AgentId.PC]
    assert isinstance(pc, ScheduledPolicy) and pc.policy_id == "P7"
    assert [pc.at(frame).policy_id for frame in (0, 999, 1000, 1999, 2000, 40000)] == [
        "P7", "P7", "P2", "P2", "random:1", "random:1"]
    assert joint[AgentId.FR].policy_id == "F3" and joint.builtin_ids is None
    # the one-decision path (evaluate.sh, the agent nodes) and the lockstep path (collection) give the same episodes
    seeds = [11, 12, 13]
    one_by_one = EpisodeRunner(lm).run("F3-P7-R4-S2", seeds, "100:pc=P2;200:pc=random:1;0:pr1=R1")
    lockstep = run_vec_episodes(VecSimulator(lm, len(seeds)), joint, seeds)
    assert [(e.t_end, e.decisions) for e in one_by_one] == [(e.t_end, e.decisions) for e in lockstep]
    unswapped = EpisodeRunner(lm).run("F3-P7-R4-S2", seeds)
    assert [e.t_end for e in one_by_one] != [e.t_end for e in unswapped]
    # swaps of every agent at time 0 are that policy from the start
    assert EpisodeRunner(lm).run("F3-P7-R4-S2", seeds, "0:fr=F1;0:pc=P2;0:pr1=R1;0:pr2=S1") == \
        EpisodeRunner(lm).run("F1-P2-R1-S1", seeds)


@pytest.mark.parametrize(("flags", "message"), [
    (["--fallback", "cdsc"], "--fallback 'cdsc': the simulator plays its fallback in the compiled core"),
    (["--swap-at", "100:pc=P7;later:pc=P2"], "part 'later:pc=P2': TIME 'later' is not a number"),
    (["--swap-at", "100:pc=F3"], "rule 'F3' is a rule of FR, not of PC"),
    (["--fallback", "best", "--real-time-factor", "100", "--trace", "{tmp}/traces"],
     "--trace with --fallback needs --real-time-factor 0"),
])
def test_launch_refuses_a_bad_fallback_or_swap_before_anything_starts(tmp_path: Path, flags: list[str],
                                                                      message: str) -> None:
    done = subprocess.run(["bash", str(ROOT / "scripts" / "launch.sh"), "--policy", "first-valid",
                           "--run-dir", str(tmp_path / "run"), *(flag.format(tmp=tmp_path) for flag in flags)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert not (tmp_path / "run").exists()  # no node was started


def test_evaluate_refuses_a_bad_swap_naming_the_part() -> None:
    done = subprocess.run(["bash", str(ROOT / "scripts" / "evaluate.sh"), "--policy", "first-valid", "--episodes",
                           "1", "--swap-at", "5:pr2=S1;5:pr3=S1"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "part '5:pr3=S1': AGENT 'pr3' is not one of" in done.stderr, done.stderr

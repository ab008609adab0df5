"""The recorder's loss check: counts per (episode uid, topic) from bursts in which episodes interleave, compared
with the episode ends' counts of what the simulator sent and received (/clock over the whole recording)."""

from __future__ import annotations


from aope_interfaces_py.topic_kinds import CLOCK
from aope_sim_node.recording.recorder import LossCheck, recording_incomplete

A, B = (7, 0, 1), (7, 1, 2)
NO_UID = (-1, -1, -1)


def test_interleaved_episodes_are_counted_per_uid() -> None:
    check = LossCheck({"/clock": CLOCK})
    check.count("/aope/sim/applied", 6, [(A, 2), (B, 1), (A, 1), (B, 1)])  # one message without a uid
    check.count("/aope/sim/applied", 1, [(B, 1)])
    assert check.recorded == {(A, "/aope/sim/applied"): 3, (B, "/aope/sim/applied"): 3}
    assert check.totals == {"/aope/sim/applied": 7}


def test_the_report_names_each_topic_with_losses() -> None:
    check = LossCheck({"/clock": CLOCK})
    check.count("/aope/sim/applied", 2, [(A, 2)])
    check.count("/clock", 4, [])
    check.episode_end(A, {"/aope/sim/applied": 3, "/clock": 5})
    check.episode_end(B, {"/aope/sim/applied": 0, "/clock": 0})
    assert check.report() == {"lost_messages": "2", "episodes_checked": "2", "episodes_unfinished": "0",
                              "lost./aope/sim/applied": "3/2", "lost./clock": "5/4"}


def test_a_complete_recording_reports_no_loss() -> None:
    check = LossCheck({"/clock": CLOCK})
    check.count("/aope/sim/episode_end", 2, [(A, 1), (B, 1)])
    check.episode_end(A, {"/aope/sim/episode_end": 1})
    check.episode_end(B, {"/aope/sim/episode_end": 1})
    assert check.report() == {"lost_messages": "0", "episodes_checked": "2", "episodes_unfinished": "0"}


def test_an_episode_whose_end_is_missing_is_reported_unfinished() -> None:
    """Its end message held its counts, so only its other messages tell of it: a start, or (a recording begun
    mid-episode) any decision."""
    check = LossCheck({"/clock": CLOCK})
    check.count("/aope/sim/episode_start", 1, [(A, 1)])
    check.count("/aope/pc/request", 3, [(B, 3)])
    check.count("/aope/sim/episode_end", 1, [(A, 1)])
    check.episode_end(A, {"/aope/sim/episode_start": 1, "/aope/sim/episode_end": 1})
    report = check.report()
    assert report == {"lost_messages": "0", "episodes_checked": "1", "episodes_unfinished": "1"}
    assert recording_incomplete(report) == 1


def test_answers_the_simulator_received_are_checked_too() -> None:
    """The issue's case: a standalone recorder that missed agents' answers reported 0 lost, counting only what the
    simulator published; the end's message_counts hold the answers it received as well."""
    from aope_interfaces_py.codec import REJECT_REASONS, EpisodeEndMsg

    end = EpisodeEndMsg(run=7, episode=0, seed=1, t_end=9, makespan_s=0.9, decisions={"FR": 1, "PC": 2, "PR1": 0,
                        "PR2": 0}, rejected=dict.fromkeys(REJECT_REASONS, 0), duplicates=0, resent=0,
                        published={"/aope/pc/request": 2}, received={"/aope/pc/action": 2})
    check = LossCheck({"/clock": CLOCK})
    check.count("/aope/pc/request", 2, [(A, 2)])
    check.count("/aope/pc/action", 1, [(A, 1)])
    check.episode_end(A, end.message_counts())
    report = check.report()
    assert report == {"lost_messages": "1", "episodes_checked": "1", "episodes_unfinished": "0",
                      "lost./aope/pc/action": "2/1"}
    assert recording_incomplete(report) == 1

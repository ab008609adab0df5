"""The recorder's loss check: counts per (episode uid, topic) from bursts in which episodes interleave, compared
with the episode ends' published counts (/clock over the whole recording); and the stamper's runs of one
episode's messages that feed it."""

from __future__ import annotations

import numpy as np

from aope_sim_node.recording.recorder import LossCheck

A, B = (7, 0, 1), (7, 1, 2)
NO_UID = (-1, -1, -1)


def test_interleaved_episodes_are_counted_per_uid() -> None:
    check = LossCheck("/clock")
    check.count("/aope/sim/applied", 6, [(A, 2), (B, 1), (A, 1), (B, 1)])  # one message without a uid
    check.count("/aope/sim/applied", 1, [(B, 1)])
    assert check.recorded == {(A, "/aope/sim/applied"): 3, (B, "/aope/sim/applied"): 3}
    assert check.totals == {"/aope/sim/applied": 7}


def test_the_report_names_each_topic_with_losses() -> None:
    check = LossCheck("/clock")
    check.count("/aope/sim/applied", 2, [(A, 2)])
    check.count("/clock", 4, [])
    check.episode_end(A, {"/aope/sim/applied": 3, "/clock": 5})
    check.episode_end(B, {"/aope/sim/applied": 0, "/clock": 0})
    assert check.report() == {"lost_messages": "2", "episodes_checked": "2", "episodes_unfinished": "0",
                              "lost./aope/sim/applied": "3/2", "lost./clock": "5/4"}


def test_a_complete_recording_reports_no_loss() -> None:
    check = LossCheck("/clock")
    check.count("/aope/sim/episode_end", 2, [(A, 1), (B, 1)])
    check.episode_end(A, {"/aope/sim/episode_end": 1})
    check.episode_end(B, {"/aope/sim/episode_end": 1})
    assert check.report() == {"lost_messages": "0", "episodes_checked": "2", "episodes_unfinished": "0"}


def test_an_episode_whose_end_is_missing_is_reported_unfinished() -> None:
    """Its end message held its published counts, so only its start tells of it."""
    check = LossCheck("/clock")
    check.episode_start(A)
    check.episode_start(B)
    check.count("/aope/sim/episode_start", 2, [(A, 1), (B, 1)])
    check.count("/aope/sim/episode_end", 1, [(A, 1)])
    check.episode_end(A, {"/aope/sim/episode_start": 1, "/aope/sim/episode_end": 1})
    assert check.report() == {"lost_messages": "0", "episodes_checked": "1", "episodes_unfinished": "1"}

"""The recorder's loss check: counts per (episode uid, topic) from bursts in which episodes interleave, compared
with the episode ends' published counts (/clock over the whole recording)."""

from __future__ import annotations

import numpy as np

from aope_sim_node.recorder import LossCheck

A, B = (7, 0, 1), (7, 1, 2)
NO_UID = (-1, -1, -1)


def test_interleaved_episodes_are_counted_per_uid() -> None:
    check = LossCheck("/clock")
    check.count(np.array([A, A, B, NO_UID, A, B]), "/aope/sim/applied")
    check.count(np.array([B]), "/aope/sim/applied")
    assert check.recorded == {(A, "/aope/sim/applied"): 3, (B, "/aope/sim/applied"): 3}
    assert check.totals == {"/aope/sim/applied": 7}


def test_the_report_names_each_topic_with_losses() -> None:
    check = LossCheck("/clock")
    check.count(np.array([A, A]), "/aope/sim/applied")
    check.count(np.array([NO_UID] * 4), "/clock")
    check.episode_end(A, {"/aope/sim/applied": 3, "/clock": 5})
    check.episode_end(B, {"/aope/sim/applied": 0, "/clock": 0})
    assert check.report() == {"lost_messages": "2", "episodes_checked": "2", "lost./aope/sim/applied": "3/2",
                              "lost./clock": "5/4"}


def test_a_complete_recording_reports_no_loss() -> None:
    check = LossCheck("/clock")
    check.count(np.array([A, B]), "/aope/sim/episode_end")
    check.episode_end(A, {"/aope/sim/episode_end": 1})
    check.episode_end(B, {"/aope/sim/episode_end": 1})
    assert check.report() == {"lost_messages": "0", "episodes_checked": "2"}

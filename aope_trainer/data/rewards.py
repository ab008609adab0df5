"""The rewards of AOPE_SPEC.md §15 — pure math on decision frames and the episode's end tick.

Each agent gets exactly one reward per decision (§15.1). Rewards are returned raw (unscaled); §15.4's scaling
(× 100/n_i for ILLR, ILGR and CDIC rewards; × 100/N for CDSC advantages) is `reward_scale(n)`.

  ILLR   local: −(time to the agent's next decision, or to T_end) in s, with the original's two quirks (§15.3):
         FR's "last action time" stays at the last reset decision's frame (3), and the physical time of the
         reset decisions is 0 (so FR's reset rewards are 0, +0.1, +0.2).
  ILGR   R_g at each agent's last decision, 0 elsewhere (§15.2);
  CDIC   the same rewards as ILGR (only the critic input differs);
  CDSC   R_g at the last decision of the joint sequence, 0 elsewhere (§16.4).

Which framework trains on which of them is the `reward` of its entry in aope_agents.learned.frameworks.
"""

from __future__ import annotations

import numpy as np

from aope_interfaces_py.agents import N_RESET_DECISIONS, TICKS_PER_S, AgentId

__all__ = [
    "global_rewards",
    "episodes_illr_rewards",
    "illr_rewards",
    "reward_scale",
    "terminal_reward",
]

def terminal_reward(t_end: int, t_ofs: float) -> float:
    """R_g of §15.2 (the code's branches): d = t_ofs − T_end/10/1000; 2d⁴ − 2 if d > 0, else −2|d|⁴ − 2."""
    if t_end < 0:
        raise ValueError(f"t_end must be a tick count >= 0, got {t_end}")
    d = t_ofs - t_end / TICKS_PER_S / 1000.0
    return 2.0 * d**4 - 2.0 if d > 0 else -2.0 * abs(d) ** 4 - 2.0


def illr_rewards(agent: AgentId, frames: np.ndarray, t_end: int) -> np.ndarray:
    """ILLR rewards of one agent's decisions (frames in decision order; FR's first four are the reset ones)."""
    frames = np.asarray(frames, dtype=np.int64)
    return episodes_illr_rewards(agent, frames, np.array([frames.size]), np.array([t_end]))


def episodes_illr_rewards(agent: AgentId, frames: np.ndarray, counts: np.ndarray, t_ends: np.ndarray) -> np.ndarray:
    """illr_rewards of several episodes at once: frames holds each episode's decisions of the agent one episode after
    the other, counts[i] of them for episode i, which ended at t_ends[i]."""
    frames = np.asarray(frames, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    t_ends = np.asarray(t_ends, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    lasts = (starts + counts - 1)[counts > 0]
    within = np.arange(frames.size) - np.repeat(starts, counts)
    decreasing = np.flatnonzero((np.diff(frames) < 0) & (within[1:] > 0))
    late = np.flatnonzero(frames[lasts] > t_ends[counts > 0])
    if decreasing.size or late.size:
        episode = np.repeat(np.arange(counts.size), counts)[decreasing[0] + 1 if decreasing.size else lasts[late[0]]]
        raise ValueError(f"{AgentId(agent).name} frames must be non-decreasing and <= t_end={t_ends[episode]}"
                         + (f" (episode index {episode} of {counts.size})" if counts.size > 1 else ""))
    physical = frames.copy()
    last_time = frames.copy()
    if agent == AgentId.FR:
        reset = within < N_RESET_DECISIONS
        physical[reset] = 0
        # the original sets FR's last action time only during reset (§15.3, Q4)
        last_reset = starts + np.minimum(N_RESET_DECISIONS, counts) - 1
        last_time[~reset] = frames[np.repeat(last_reset, counts)[~reset]]
    next_time = np.empty_like(physical)
    next_time[:-1] = physical[1:]
    next_time[lasts] = t_ends[counts > 0]
    return (last_time - next_time) / TICKS_PER_S


def global_rewards(n: int, r_g: float) -> np.ndarray:
    """n rewards: 0 everywhere and R_g at the last one (ILGR/CDIC per agent, CDSC on the joint sequence)."""
    rewards = np.zeros(n)
    if n:
        rewards[-1] = r_g
    return rewards


def reward_scale(n: int) -> float:
    """§15.4 (b_ave_trs): 100/n, n = the agent's decisions (ILLR/ILGR/CDIC) or all decisions (CDSC)."""
    if n < 1:
        raise ValueError(f"reward scale needs n >= 1 decisions, got {n}")
    return 100.0 / n

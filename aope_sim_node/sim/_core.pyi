"""AOPE compiled core (C++17, pybind11): the tick-exact simulator of AOPE_SPEC.md §1–§14, §17, §20.

Only aope_sim_node.sim.compiled imports this module (every other one takes its parts from there); the simulator
is used through Simulator / VecSimulator.

Order data, in the form OrderSet.backend_args() gives it: ship_types[s] / ship_counts[s] are the order lines of
shipment s (uniq_ship order) as type indices (uniq_type order) and piece counts in file order; type_locations[j]
is the storage location 0..5 of type j.

Idle stretches (timers counting down, conveyor items running freely at 12 px/tick, robots waiting for the
carousel) are skipped in closed form; every decision, payload, snapshot and the end tick are identical to
ticking one tick at a time (tests/test_core_cpp.py checks that). While events are recorded it ticks one by one.

GIL policy: Sim's methods hold the GIL (each call is short). VecSim.reset/step and run_episodes release it while
they simulate; run_episodes can also spread its episodes over n_threads C++ threads. fill_message_headers and
fill_float64_payloads (the bag writer's record builders) release it while they copy, so the writer's compression
threads build their chunks in parallel.

Errors: an invalid action or a bad argument raises ValueError (the message names the agent, k, tick and the valid
actions; the state is unchanged); calls out of order (before reset, after the end) and hitting the t_max cap of
200000 updates raise RuntimeError.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

__version__: str
TICK_CAP: int
"""t_max: an episode that has not ended after this many per-tick updates raises RuntimeError (§1)."""

class Sim:
    """One episode at a time, one decision at a time: the Backend protocol of aope_sim_node/sim/contract.py."""

    def __init__(self, ship_types: list[list[int]], ship_counts: list[list[int]], type_locations: list[int]) -> None:
        """Validates the order data (ValueError naming the field, index and value)."""
    def reset(self, seed: int) -> None:
        """random.seed(seed) bit-exact (any int), then stop at the first request (FR, k 0, frame 0)."""
    @property
    def done(self) -> bool: ...
    @property
    def k(self) -> int:
        """Index of the pending decision in the joint sequence (the number of decisions made so far)."""
    @property
    def agent(self) -> int:
        """AgentId of the pending request (0 FR, 1 PC, 2 PR1, 3 PR2)."""
    @property
    def conveyor(self) -> int:
        """Deciding conveyor 0..2 for PC, -1 for the other agents."""
    @property
    def frame(self) -> int:
        """Decision tick: 0..3 for the four reset decisions of FR, else the tick."""
    @property
    def tick(self) -> int:
        """Physical tick t: 0 during the reset decisions, T_end once done."""
    @property
    def t_end(self) -> int:
        """T_end in ticks once done, else -1."""
    @property
    def seed(self) -> int: ...
    @property
    def decision_counts(self) -> tuple[int, int, int, int]:
        """Decisions made per agent (FR, PC, PR1, PR2), the four reset decisions included."""
    @property
    def n_ship(self) -> int: ...
    @property
    def n_type(self) -> int: ...
    def n_actions(self, agent: int) -> int: ...
    def actor_dim(self, agent: int) -> int:
        """obs dim + n_actions + 1."""
    @property
    def global_dim(self) -> int:
        """177 + n_ship + n_type + 7."""
    @property
    def skip_idle_ticks(self) -> bool:
        """Skip idle stretches in closed form (default True). False ticks one by one (for checks)."""
    @skip_idle_ticks.setter
    def skip_idle_ticks(self, on: bool) -> None: ...
    def mask(self) -> npt.NDArray[np.int8]:
        """0/1 mask of the pending request (a fresh copy)."""
    def observation(self) -> npt.NDArray[np.float64]:
        """§14.1–14.4: 7 / 28 / 27 / 119 values, built now for the pending request."""
    def actor_input(self) -> npt.NDArray[np.float64]:
        """observation ++ mask ++ [frame / 5e4]."""
    def global_state(self) -> npt.NDArray[np.float64]:
        """The critic input of §14.5 (global_dim values)."""
    def rule_features(self) -> npt.NDArray[np.float64]:
        """§17 true-state features [n_actions, RULE_FEATURE_DIMS[agent]], rows of invalid actions 0
        (layout in aope_sim_node/sim/contract.py; PR1 distance = 82 − x_head)."""
    def builtin_action(self, spec: str) -> int:
        """The action the built-in policy `spec` of the deciding agent (first-valid, last-valid, random:N or its §17
        rule, e.g. "P7" for PC) takes for the pending request, as run_episodes plays it (ValueError for a spec that
        is not one)."""
    def step(self, action: int) -> bool:
        """Apply the action to the pending request and run to the next one; True at the episode's end."""
    def run_until(self, last_tick: int) -> bool:
        """Defer the pending decision (its unit waits with no change of its own state, status waiting
        "controller") and run ticks, tick by tick, until tick last_tick has run or another agent reaches a decision
        point (then pending, as after step()); True at the episode's end. RuntimeError for a reset decision."""
    def decide(self, agent: int, action: int) -> None:
        """Apply the agent's pending or deferred decision where the world is now, without running on (ValueError
        for an invalid action, state unchanged; RuntimeError when the agent owes no decision). With nothing
        deferred, decide() then run_until(a large tick) is step()."""
    @property
    def has_pending(self) -> bool:
        """A decision is pending: False after decide() took it or run_until() stopped between ticks."""
    def deferred(self) -> dict[int, tuple[int, int]]:
        """The deferred decisions: agent -> (k, frame) of its request."""
    def snapshot(self) -> dict:
        """The whole state now (mid-tick while a decision is pending):
        {"t", "phase" (carousel φ of the tick; slot k is at position (k + φ) mod 28),
         "conveyors": [{"items": [[x, type], ...] head first, "loading_type" (-1 none), "put_countdown",
                        "lock_x" (256 unlocked), "n_loading",
                        "n_picked" (items that left at the head so far)}] × 3,
         "carousel": [type or -1 per slot 0..27],
         "boxes": [{"ship", "unsorted": [[type, pieces], ...] in order-line order, "completed", "swap_timer"}]
                  (the boxes allocated so far: fewer than 4 only during the reset decisions),
         "pr1": {"started", "pos", "dir", "flags" (list order), "w_move", "w_rot", "w_pick", "w_place",
                 "scheduled", "held": [types]},
         "pr2": {"started", "pos", "dir", "flags", "w_move", "w_rot", "w_pick", "w_place", "target" (-1 none),
                 "held" (type or -1)},
         "n_backlog", "n_loading", "n_conv", "n_rot", "n_sorted", "n_alloc"}"""
    def set_event_recording(self, on: bool) -> None:
        """At the end of every tick (and in the terminal tick, after FR) derive each unit's status and record a
        change of (status, reason); the last status of each unit is kept until reset, so the first recorded tick
        reports all 9 units. Skipping is off while recording."""
    def drain_events(self) -> list[tuple[int, str, int, str, str]]:
        """(tick, process, index, status, reason) since the last drain; reset() discards undrained events.
        process "FR" (index = slot) / "PC" (conveyor) / "PR1" / "PR2" (index 0); statuses: FR swapping "box swap",
        working, idle; PC blocked "upstream item", loading, working, idle; PR1 idle "not started", waiting
        "pick point", waiting "carousel", idle, working; PR2 idle "not started", waiting "carousel", idle,
        working (reason "" unless given); a unit whose decision is deferred (run_until) waiting "controller"."""

class VecSim:
    """N episodes in lockstep. The request fields of all episodes live in numpy arrays owned by the VecSim
    (the same array objects for its whole life, filled in place by reset/step/fill_*):

      seeds      int64 [N]           episode seeds
      agent      int64 [N]           AgentId of the pending request, -1 once done (or before reset)
      k          int64 [N]           pending decision index, -1 once done
      frame      int64 [N]           decision tick, -1 once done
      conveyor   int64 [N]           PC's conveyor, -1 otherwise
      done       bool  [N]
      masks      int8  [N, a_max]    the pending mask, zero-padded; all 0 once done
      t_end      int64 [N]           -1 until done
      decisions  int64 [N, 4]        decisions so far per agent
    and, refreshed only by their fill_* call (rows of done episodes 0, rows zero-padded):
      actor_inputs   float64 [N, d_max]
      global_states  float64 [N, global_dim]
      rule_features  float64 [N, a_max, 4]   (columns beyond RULE_FEATURE_DIMS[agent] are 0)
    """

    def __init__(self, ship_types: list[list[int]], ship_counts: list[list[int]], type_locations: list[int],
                 n_envs: int) -> None: ...
    def __len__(self) -> int: ...
    @property
    def n_envs(self) -> int: ...
    @property
    def a_max(self) -> int:
        """max(n_ship, n_type, 3, 4)."""
    @property
    def d_max(self) -> int:
        """The largest actor input dimension."""
    @property
    def global_dim(self) -> int: ...
    def n_actions(self, agent: int) -> int: ...
    def actor_dim(self, agent: int) -> int: ...
    @property
    def all_done(self) -> bool:
        """True when every episode has ended (or none was reset)."""
    def reset(self, seeds: npt.ArrayLike) -> None:
        """Reset episode i with seeds[i] (int64 [N]) and publish the first requests."""
    def step(self, actions: npt.ArrayLike) -> None:
        """Apply actions[i] (int64 [N]) to every episode not done (entries of done episodes are ignored) and
        run each to its next request. All actions are checked first: ValueError naming the episode, nothing
        stepped. RuntimeError when every episode has ended."""
    def fill_actor_inputs(self) -> npt.NDArray[np.float64]:
        """Fill and return `actor_inputs`."""
    def fill_global_states(self) -> npt.NDArray[np.float64]:
        """Fill and return `global_states`."""
    def fill_rule_features(self) -> npt.NDArray[np.float64]:
        """Fill and return `rule_features`."""
    def snapshot(self, index: int) -> dict:
        """Sim.snapshot() of episode `index` (IndexError outside 0..N-1)."""
    @property
    def seeds(self) -> npt.NDArray[np.int64]: ...
    @property
    def agent(self) -> npt.NDArray[np.int64]: ...
    @property
    def k(self) -> npt.NDArray[np.int64]: ...
    @property
    def frame(self) -> npt.NDArray[np.int64]: ...
    @property
    def conveyor(self) -> npt.NDArray[np.int64]: ...
    @property
    def done(self) -> npt.NDArray[np.bool_]: ...
    @property
    def t_end(self) -> npt.NDArray[np.int64]: ...
    @property
    def decisions(self) -> npt.NDArray[np.int64]: ...
    @property
    def masks(self) -> npt.NDArray[np.int8]: ...
    @property
    def actor_inputs(self) -> npt.NDArray[np.float64]: ...
    @property
    def global_states(self) -> npt.NDArray[np.float64]: ...
    @property
    def rule_features(self) -> npt.NDArray[np.float64]: ...

def run_episodes(ship_types: list[list[int]], ship_counts: list[list[int]], type_locations: list[int],
                 seeds: npt.ArrayLike, policy: str | list[str], n_threads: int = 1, skip_idle_ticks: bool = True,
                 ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Play one episode per seed entirely in C++; returns (t_end int64 [N], decisions int64 [N, 4]).

    policy: four per-agent specs [FR, PC, PR1, PR2], or one string: a rule combination "F3-P7-R4-S2" or one spec
    for all agents. A per-agent spec is "first-valid" | "last-valid" | "random" (= "random:0") | "random:N"
    (aope_sim_node.sim.counter_rng keyed by (seed, agent, k, N), bit for bit) | the agent's §17 rule "F0".."F7",
    "P0".."P7", "R0".."R7" (head-item reading: count = head run, distance = 82 − x_head), "S0".."S7"; ties go to
    the lowest action index. Episode i goes to thread i mod n_threads; results do not depend on n_threads.
    skip_idle_ticks=False ticks one by one (same results; for checks and benchmarks)."""

def check_builtin_policy(spec: str, agent: int) -> None:
    """Raise ValueError unless `spec` is a built-in policy of the agent (first-valid, last-valid, random:N, its §17
    rule), as run_episodes and Sim.builtin_action take it."""

def counter_hash(seed: int, agent: int, k: int, stream: int = 0) -> int:
    """aope_sim_node.sim.counter_rng.counter_hash as the built-in random policy computes it."""

def counter_choose(mask: npt.ArrayLike, seed: int, agent: int, k: int, stream: int = 0) -> int:
    """The action the built-in random:stream policy takes for this mask and key."""

class MlpActor:
    """The §16.1 actor in float32 with the §16.2 masked distribution (aope_agents.learned.mlp); every row's result
    depends on that row alone, bit for bit, whatever the batch size, thread count or SIMD width (mlp.hpp)."""

    def __init__(self, layers: list[tuple[npt.ArrayLike, npt.ArrayLike]]) -> None:
        """layers: [(weight float32 [out, in], bias float32 [out]), ...] in order, tanh between them."""
    @property
    def input_dim(self) -> int: ...
    @property
    def n_actions(self) -> int: ...
    def logits(self, x: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Logits [rows, n_actions] of the actor inputs x float64 [rows, input_dim] (rounded to float32 first)."""
    def act(self, x: npt.ArrayLike, masks: npt.ArrayLike, seeds: npt.ArrayLike, agent: int, ks: npt.ArrayLike,
            stream: int, greedy: bool) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """(actions, log_probs) of p = softmax(logits), q = p ⊙ mask, π̂ = q/Σq: sampled by inverse CDF in index
        order with u = top 53 bits of counter_hash(seeds[r], agent, ks[r], stream) / 2^53 and log π̂(a), or greedy
        (the first argmax of q, log_prob 0). ValueError naming the row when a mask has no valid action."""

def noise_normals(seed: int, n: int) -> npt.NDArray[np.float64]:
    """The first n noise draws normalvariate(0, 0.2) after random.seed(seed), as the simulator makes them."""

def fill_float64_payloads(out: npt.NDArray[np.uint8], payload_template: bytes,
                          fields: list[tuple[int, npt.NDArray[np.float64]]], rows: npt.ArrayLike,
                          ) -> tuple[int, int] | None:
    """Write m CDR payloads of float64-array messages (aope_sim_node.recording.wire_blocks.BlockEncoder's fast path).

    out: [m, len(payload_template)] uint8 with contiguous rows (any row stride, e.g. the payload columns of a bag
    writer's records); each payload gets the template's bytes, and for each field (payload_offset, float64
    [n, width]) the width doubles of row rows[i] at payload_offset. The GIL is released while it copies, and every
    copied double is checked: returns None, or (message index i, payload byte offset) of the first NaN or ±inf
    (the payloads before it are complete). ValueError for a bad shape, a field outside the payload, overlapping
    fields or a row outside a field."""

class DecisionStamper:
    """The recorder's per-message work on requests, answers and applied decisions
    (aope_sim_node.recording.stamps.DecisionStamper wraps it): match each message against the registered layouts, read
    its episode uid and stamp it with its decision's sim tick — the frame, or 0 for reset_agent's decisions
    k < reset_decisions; an answer the tick of its request, pending or among the recently applied ones (two
    generations of APPLIED_GENERATION decisions), else −1. The GIL is released while it matches, stamps and copies."""

    APPLIED_GENERATION: ClassVar[int]

    def __init__(self, reset_agent: int, reset_decisions: int, wire_version: float,
                 columns: dict[int, dict[str, int]]) -> None:
        """columns: per kind (0 request, 1 action, 2 applied), the column in the float64 data of each field read:
        wire_version, run, episode, seed, k, and agent and frame but for answers."""
    def add_layout(self, message_bytes: int, prefix: bytes, mask: bytes, kind: int) -> None:
        """Register a validated Float64MultiArray layout of message_bytes: its CDR prefix compared under mask (0 on
        padding) and kind 0 request, 1 action, 2 applied; each field's offset is the prefix length + 8 × its
        column. ValueError for an inconsistent layout."""
    def clear_layouts(self) -> None:
        """Forget every registered layout (pending requests are kept)."""
    def stamp(self, messages: list[bytes], unknown_ok: bool) -> tuple[Any, ...]:
        """(ticks int64 [n], python_rows int64 [m], blocks, uid_runs): ticks −1 where a message is not stamped;
        python_rows the messages left to the caller (no registered layout, another wire version, fields that are
        not integers); blocks one (payloads uint8 [c, size], rows int64 [c]) per message size in order of
        appearance, every message in one; uid_runs ((run, episode, seed), count) per run of consecutive stamped
        messages of one episode. When a message matches no layout and unknown_ok is false, nothing is stamped
        and no state changes: (None, unknown_rows, None, None)."""
    @property
    def pending_requests(self) -> int:
        """Requests whose decision is not applied yet."""

def fill_message_headers(out: npt.NDArray[np.uint8], channel_id: int, first_sequence: int,
                         log_times: npt.ArrayLike, publish_times: npt.ArrayLike) -> None:
    """Write the 31-byte MCAP Message record header at the start of each row of out ([m, record_bytes] uint8 with
    contiguous rows; GIL released): opcode 0x05, uint64 record length (record_bytes − 9), uint16 channel id,
    uint32 sequence first_sequence + i, uint64 log_times[i], uint64 publish_times[i], little endian. ValueError
    for a bad shape or a channel id or sequence outside uint16 / uint32."""

// The AOPE simulator, tick-exact with the authors' code (AOPE_SPEC.md §1–§14), as a resumable state machine:
// advance() runs ticks until the next decision point and stops there, apply() carries out the pending
// decision and resumes the tick exactly where it stopped; run_until() and decide() let the world run on with
// decisions outstanding, their units waiting (deferred decisions). No Python in here; bindings.cpp wraps it.
#pragma once

#include <array>
#include <climits>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "py_random.hpp"

namespace aope {

enum Agent : int { kFR = 0, kPC = 1, kPR1 = 2, kPR2 = 3 };

constexpr int kSlots = 4;
constexpr int kConveyors = 3;
constexpr int kLocations = 6;
constexpr int kCarousel = 28;
constexpr int kXEnd = 82;
constexpr int kUnlocked = 256;
constexpr int kNone = -1;
constexpr int kTickCap = 200000;
constexpr int kObsDims[4] = {7, 28, 27, 119};
constexpr int kRuleFeatureDims[4] = {4, 2, 2, 2};

// The order data in index form (uniq_ship / uniq_type order), validated once and shared by episodes.
struct Orders {
    Orders(const std::vector<std::vector<int>>& ship_types, const std::vector<std::vector<int>>& ship_counts,
           const std::vector<int>& type_locations);
    int n_ship = 0, n_type = 0, n_items = 0, n_orders = 0;
    std::vector<std::vector<std::pair<int, int>>> need;  // per ship: (type, count) in file order
    std::vector<int> ship_items, ship_lines;
    std::vector<int> location;  // per type, 0..5
    std::vector<int> entry_x;   // per type: 82 − 3600·(loc+1)
    int n_actions(int agent) const;
    int actor_dim(int agent) const { return kObsDims[agent] + n_actions(agent) + 1; }
    int global_dim() const { return 177 + n_ship + n_type + 3 + 4; }
};

// Robot status flags; a robot's flag list keeps insertion order (it is reported in snapshots).
enum Flag : uint8_t { kFree, kMoving, kCanPick, kPicking, kRotating1, kRotating2, kCanPlace, kPlacing, kFlagCount };
extern const char* const kFlagNames[kFlagCount];

struct FlagList {
    uint8_t items[kFlagCount] = {};
    int size = 0;
    unsigned bits = 0;
    bool has(Flag f) const { return bits & (1u << f); }
    void add(Flag f);
    void remove(Flag f);
    void replace(Flag from, Flag to);  // in place, keeping the list order
};

struct Robot {
    bool started = false;
    int start_countdown = 0;
    int pos = 0;
    int dir = 2;
    FlagList flags;
    int w_move = 0, w_rot = 0, w_pick = 0, w_place = 0;
    bool scheduled = false;  // PR1 only
    int target = 0;          // PR2 only: box index or kNone
    int held = kNone;        // the one held type (PR1 holds at most one item per pick)
};

struct Box {
    int ship = kNone;
    std::vector<std::pair<int, int>> unsorted;  // (type, remaining) in need order, zero entries removed
    std::vector<int> remaining;                 // per type, for O(1) lookups
    int total = 0;
    bool completed = false;
    int swap_timer = 0;
    bool needs(int type) const { return remaining[type] > 0; }
};

struct Conveyor {
    std::vector<int> xs, types;  // head (largest x) first; strictly decreasing x
    int loading_type = kNone;
    int put_countdown = 0;
    int lock_x = kUnlocked;
    int picked = 0;  // items that left at the head so far: item i (head first) is the conveyor's item picked + i
    int size() const { return int(xs.size()); }
};

struct LoadingBatch {
    int type, remaining;
};

// One status-change event of a process unit (the "state for pictures").
enum Process : uint8_t { kProcFR, kProcPC, kProcPR1, kProcPR2 };
enum Status : uint8_t { kIdle, kWorking, kSwapping, kLoading, kBlocked, kWaiting, kStatusCount };
enum Reason : uint8_t {
    kNoReason, kBoxSwap, kUpstreamItem, kNotStarted, kPickPoint, kCarouselTaken, kController, kReasonCount
};
extern const char* const kProcessNames[4];
extern const char* const kStatusNames[kStatusCount];
extern const char* const kReasonNames[kReasonCount];

struct Event {
    int tick;
    uint8_t process, index, status, reason;
};

// A decision put aside by run_until(): its request (k, frame, mask) is out, its unit waits for it.
struct DeferredDecision {
    bool waiting = false;
    uint8_t kind = 0;  // Sim::Kind
    int index = 0;     // box slot for FR, conveyor for PC
    int k = 0, frame = 0;
    std::vector<int8_t> mask;
};

class Sim {
public:
    explicit Sim(const Orders& orders);

    void reset(int64_t seed);
    // Applies the pending decision (validated) and runs to the next one; true when the episode has ended.
    bool step(int64_t action);
    bool is_valid(int64_t action) const {
        return action >= 0 && action < n_actions() && masks_[pending_agent_][size_t(action)];
    }
    // Why `action` is not legal for the pending request (call when !is_valid(action)).
    std::string invalid_reason(int64_t action) const;

    // Deferred decisions (a paced run whose controller answers late; README, "--fallback"). run_until() puts the
    // pending decision aside and runs the world on, tick by tick, with each deferred decision's unit idle (no change
    // of its own state; status waiting/"controller"): until tick `last_tick` has run, or until another agent reaches
    // a decision point, which is then pending as after step(). decide() applies an agent's pending or deferred
    // decision where the world is now, without running on. While nothing is deferred, decide() then run_until(any)
    // is step(). True when the episode has ended. The four reset decisions (before sim time starts) are not deferred.
    bool run_until(int last_tick);
    void decide(int agent, int64_t action);
    bool has_pending() const { return pending_now_ && !done_; }
    const DeferredDecision& deferred(int agent) const { return deferred_[size_t(agent)]; }
    int n_deferred() const { return n_deferred_; }

    bool is_reset() const { return is_reset_; }
    bool done() const { return done_; }
    int k() const { return k_; }
    int agent() const { return pending_agent_; }
    int conveyor() const { return pending_agent_ == kPC ? pending_index_ : kNone; }
    int frame() const { return frame_; }
    int tick() const { return t_; }
    int t_end() const { return done_ ? t_ : kNone; }
    int64_t seed() const { return seed_; }
    const std::array<int, 4>& decision_counts() const { return decisions_; }
    const Orders& orders() const { return orders_; }
    const std::vector<int8_t>& mask() const { return masks_[pending_agent_]; }
    int n_actions() const { return orders_.n_actions(pending_agent_); }

    // Lazy payloads of the pending request, written to `out` (sizes: obs dim, actor dim, global dim,
    // n_actions × row_stride for the rule features, whose rows of invalid actions stay as the caller set them).
    void observation(double* out) const;
    void actor_input(double* out) const;
    void global_state(double* out) const;
    void rule_features(double* out, int row_stride) const;

    // Read-only state for snapshots and built-in policies.
    int phase() const { return phi_; }
    const std::array<Conveyor, kConveyors>& conveyors() const { return conveyors_; }
    const std::array<int, kCarousel>& carousel() const { return carousel_; }
    int n_boxes() const { return n_boxes_; }
    const std::array<Box, kSlots>& boxes() const { return boxes_; }
    const Robot& pr1() const { return pr1_; }
    const Robot& pr2() const { return pr2_; }
    int n_backlog() const { return backlog_total_; }
    int n_loading() const { return loading_total_; }
    int n_conv() const { return n_conv_; }
    int n_rot() const { return rot_total_; }
    int n_sorted() const { return n_sorted_; }
    int n_alloc() const { return n_alloc_; }
    int batch_remaining(int type) const;

    // Idle stretches are skipped in closed form unless events are recorded; off = tick by tick (for checks).
    void set_skip_idle_ticks(bool on) { skip_idle_ticks_ = on; }
    bool skip_idle_ticks() const { return skip_idle_ticks_; }

    void set_event_recording(bool on);
    std::vector<Event> drain_events();

private:
    enum class Stage : uint8_t { kTickStart, kFR, kPR2, kPR1, kPCMoveLoad, kPCSelect, kTickEnd };
    enum class Kind : uint8_t { kFRReset, kFRSlot, kPR2Free, kPR2Placed, kPR1Free, kPR1Placed, kPC };

    void advance();
    void apply(int action);
    void carry_out(Kind kind, int index, int action);
    bool waits(Agent agent) const { return n_deferred_ > 0 && deferred_[agent].waiting; }
    void pend(Agent agent, Kind kind, int index);

    bool fr_phase();
    bool pr2_phase();
    bool pr1_phase();
    void pc_move();
    void pc_load();
    bool pc_select();
    void end_tick_events();
    int quiet_ticks() const;
    int robot_quiet_ticks(const Robot& robot, bool is_pr1) const;
    int conveyor_quiet_ticks(const Conveyor& c, bool pc_has_candidates) const;
    template <typename Condition>
    int ticks_until_slot(int position, Condition condition) const;
    void skip_ticks(int n);

    void allocate(int ship, int slot);
    void tick_timers(Robot& robot, bool pr1);
    bool pr2_candidate(int b) const;
    bool pr2_candidates_to_mask();
    void set_pr1_mask();
    int place_time();
    void move_robot(Robot& robot, int to, int ticks_per_step);
    int slot_at(int position) const { return ((position - phi_) % kCarousel + kCarousel) % kCarousel; }

    void fr_obs(double* out) const;
    void pc_conveyor_block(double* out) const;
    void pc_loading_block(double* out, int blanked) const;
    void pr1_obs(double* out, bool with_backlog) const;
    void pr2_header(double* out) const;
    void backlog_by_location(int* pieces, bool exclude_now, bool exclude_current) const;
    bool is_loading_type(int type) const;
    int head_run(const Conveyor& c) const;
    void status_of_units(std::array<std::pair<uint8_t, uint8_t>, 9>& out) const;

    const Orders orders_;
    PyRandom noise_;
    int64_t seed_ = 0;
    bool is_reset_ = false, done_ = false;
    int t_ = 0, phi_ = 0, k_ = 0, frame_ = 0;
    std::array<int, 4> decisions_{};

    Stage stage_ = Stage::kTickStart;
    int fr_slot_ = 0, fr_finished_ = 0, pc_conv_ = 0;
    Agent pending_agent_ = kFR;
    Kind pending_kind_ = Kind::kFRReset;
    int pending_index_ = 0;  // reset decision / box slot for FR, conveyor for PC
    bool pending_now_ = false;  // a decision is pending (false when decide() took it or run_until() stopped at a tick)
    std::array<DeferredDecision, 4> deferred_;
    int n_deferred_ = 0;
    int last_tick_ = INT_MAX;  // run_until(): advance() stops before a later tick

    std::array<std::vector<int8_t>, 4> masks_;
    std::vector<uint8_t> allocated_;
    int n_alloc_ = 0, unalloc_lines_ = 0, unalloc_items_ = 0;
    std::array<Box, kSlots> boxes_;
    int n_boxes_ = 0;

    std::vector<int> backlog_;  // pieces per type
    int backlog_total_ = 0, backlog_distinct_ = 0;
    std::vector<LoadingBatch> loading_list_;
    int loading_total_ = 0;
    std::array<int, kConveyors> loading_now_{};  // types recorded in this tick's loading step
    int n_loading_now_ = 0;
    std::array<Conveyor, kConveyors> conveyors_;
    int n_conv_ = 0;
    bool conv_ever_ = false;
    std::array<int, kCarousel> carousel_{};
    int carousel_count_ = 0;
    std::vector<int> rot_;  // pieces per type in state rot
    int rot_total_ = 0;
    bool rot_ever_ = false;
    int n_sorted_ = 0;
    Robot pr1_, pr2_;

    bool skip_idle_ticks_ = true;
    bool recording_ = false;
    std::vector<Event> events_;
    std::array<std::pair<uint8_t, uint8_t>, 9> last_status_{};
    bool have_last_status_ = false;
};

}  // namespace aope

#include "sim.hpp"

#include <algorithm>
#include <climits>
#include <cstdlib>
#include <sstream>
#include <stdexcept>

namespace aope {

namespace {

constexpr int kFrameAtStart = 4;  // t after the four reset decisions (§1)
constexpr int kSwapTicks = 300;
constexpr int kConveyorSpeed = 12;
constexpr int kItemSpacing = 6;
constexpr int kPutTicks = 40;
constexpr int kPlaceTicks = 20;
constexpr int kPR1StartTicks = 200;
constexpr int kPR1Pick = 20, kPR1Rotate = 30, kPR1MovePerStep = 50;
constexpr int kPR2Pick = 10, kPR2Rotate = 20, kPR2MovePerStep = 30;
constexpr int kPR1PlacePosition = 26;  // [QUIRK] conveyor 0's place position, whatever conveyor PR1 is at (§9)
constexpr int kPR2PickPosition[kSlots] = {8, 9, 11, 13};
constexpr int kDwellTicks = 20;
constexpr double kNoiseSigma = 0.2;
constexpr double kNoiseTicksPerS = 10.0;
constexpr double kFrameScale = 5e4;

double norm_x(int x) { return (x + 21700.0) / 21700.0 * 20.0 - 10.0; }

int storage_distance(int location) { return 3600 * (location + 1); }

// Items queued nose to tail from the pick point (82, 76, 70, ...): they cannot move.
int packed_prefix(const Conveyor& c) {
    int i = 0;
    while (i < c.size() && c.xs[i] == kXEnd - kItemSpacing * i) ++i;
    return i;
}

}  // namespace

const char* const kFlagNames[kFlagCount] = {"free",      "moving",    "can_pick",  "picking",
                                            "rotating1", "rotating2", "can_place", "placing"};
const char* const kProcessNames[4] = {"FR", "PC", "PR1", "PR2"};
const char* const kStatusNames[kStatusCount] = {"idle", "working", "swapping", "loading", "blocked", "waiting"};
const char* const kReasonNames[kReasonCount] = {"", "box swap", "upstream item", "not started", "pick point",
                                                "carousel", "controller"};

// ---------------------------------------------------------------------------------------------------- orders

Orders::Orders(const std::vector<std::vector<int>>& ship_types, const std::vector<std::vector<int>>& ship_counts,
               const std::vector<int>& type_locations) {
    n_ship = int(ship_types.size());
    n_type = int(type_locations.size());
    if (n_ship == 0) throw std::invalid_argument("orders: ship_types is empty, expected at least one shipment");
    if (n_type == 0) throw std::invalid_argument("orders: type_locations is empty, expected at least one type");
    if (ship_counts.size() != ship_types.size()) {
        std::ostringstream msg;
        msg << "orders: ship_counts has " << ship_counts.size() << " shipments, ship_types has " << n_ship;
        throw std::invalid_argument(msg.str());
    }
    for (int j = 0; j < n_type; ++j) {
        int loc = type_locations[j];
        if (loc < 0 || loc >= kLocations) {
            std::ostringstream msg;
            msg << "orders: type_locations[" << j << "] = " << loc << ", expected a storage location 0..5";
            throw std::invalid_argument(msg.str());
        }
        location.push_back(loc);
        entry_x.push_back(kXEnd - storage_distance(loc));
    }
    std::vector<int> seen_in_ship(n_type, -1);
    for (int s = 0; s < n_ship; ++s) {
        const auto& types = ship_types[s];
        const auto& counts = ship_counts[s];
        if (types.empty() || types.size() != counts.size()) {
            std::ostringstream msg;
            msg << "orders: shipment " << s << " has " << types.size() << " types and " << counts.size()
                << " counts, expected the same non-zero number";
            throw std::invalid_argument(msg.str());
        }
        std::vector<std::pair<int, int>> lines;
        int items = 0;
        for (size_t i = 0; i < types.size(); ++i) {
            int y = types[i], count = counts[i];
            std::ostringstream msg;
            if (y < 0 || y >= n_type) {
                msg << "orders: ship_types[" << s << "][" << i << "] = " << y << ", expected a type index 0.."
                    << n_type - 1;
            } else if (count <= 0) {
                msg << "orders: ship_counts[" << s << "][" << i << "] = " << count << ", expected a positive count";
            } else if (seen_in_ship[y] == s) {
                msg << "orders: ship_types[" << s << "][" << i << "] = " << y << " appears twice in shipment " << s;
            }
            if (!msg.str().empty()) throw std::invalid_argument(msg.str());
            seen_in_ship[y] = s;
            lines.emplace_back(y, count);
            items += count;
        }
        need.push_back(std::move(lines));
        ship_items.push_back(items);
        ship_lines.push_back(int(types.size()));
        n_items += items;
        n_orders += int(types.size());
    }
}

int Orders::n_actions(int agent) const {
    switch (agent) {
        case kFR: return n_ship;
        case kPC: return n_type;
        case kPR1: return kConveyors;
        default: return kSlots;
    }
}

// ---------------------------------------------------------------------------------------------------- flags, box

void FlagList::add(Flag f) {
    if (has(f)) return;
    items[size++] = f;
    bits |= 1u << f;
}

void FlagList::remove(Flag f) {
    if (!has(f)) return;
    int out = 0;
    for (int i = 0; i < size; ++i)
        if (items[i] != f) items[out++] = items[i];
    size = out;
    bits &= ~(1u << f);
}

void FlagList::replace(Flag from, Flag to) {
    for (int i = 0; i < size; ++i)
        if (items[i] == from) items[i] = to;
    bits = (bits & ~(1u << from)) | (1u << to);
}

// ---------------------------------------------------------------------------------------------------- episode

Sim::Sim(const Orders& orders) : orders_(orders) {}

void Sim::reset(int64_t seed) {
    noise_.seed(seed);
    seed_ = seed;
    is_reset_ = true;
    done_ = false;
    t_ = 0;
    phi_ = 0;
    k_ = 0;
    decisions_ = {};
    stage_ = Stage::kTickStart;
    fr_slot_ = fr_finished_ = pc_conv_ = 0;

    masks_[kFR].assign(orders_.n_ship, 1);
    masks_[kPC].assign(orders_.n_type, 0);
    masks_[kPR1].assign(kConveyors, 1);
    masks_[kPR2].assign(kSlots, 0);
    allocated_.assign(orders_.n_ship, 0);
    n_alloc_ = 0;
    unalloc_lines_ = orders_.n_orders;
    unalloc_items_ = orders_.n_items;
    for (Box& box : boxes_) {
        box.ship = kNone;
        box.unsorted.clear();
        box.remaining.assign(orders_.n_type, 0);
        box.total = 0;
        box.completed = false;
        box.swap_timer = 0;
    }
    n_boxes_ = 0;

    backlog_.assign(orders_.n_type, 0);
    backlog_total_ = backlog_distinct_ = 0;
    loading_list_.clear();
    loading_total_ = 0;
    n_loading_now_ = 0;
    conveyors_ = {};
    n_conv_ = 0;
    conv_ever_ = false;
    carousel_.fill(kNone);
    carousel_count_ = 0;
    rot_.assign(orders_.n_type, 0);
    rot_total_ = 0;
    rot_ever_ = false;
    n_sorted_ = 0;

    pr1_ = Robot{};
    pr1_.start_countdown = kPR1StartTicks;
    pr1_.flags.add(kFree);
    pr2_ = Robot{};
    pr2_.flags.add(kFree);

    events_.clear();
    have_last_status_ = false;
    for (DeferredDecision& d : deferred_) d.waiting = false;
    n_deferred_ = 0;
    last_tick_ = INT_MAX;
    pend(kFR, Kind::kFRReset, 0);
}

void Sim::pend(Agent agent, Kind kind, int index) {
    pending_agent_ = agent;
    pending_kind_ = kind;
    pending_index_ = index;
    pending_now_ = true;
    frame_ = kind == Kind::kFRReset ? index : t_;
}

std::string Sim::invalid_reason(int64_t action) const {
    int n = n_actions();
    std::ostringstream msg;
    if (action < 0 || action >= n) {
        msg << "out of range 0.." << n - 1;
    } else if (!masks_[pending_agent_][action]) {
        msg << "masked out; valid actions:";
        for (int a = 0; a < n; ++a)
            if (masks_[pending_agent_][a]) msg << ' ' << a;
    }
    return msg.str();
}

bool Sim::step(int64_t action) {
    if (!is_reset_) throw std::runtime_error("Sim.step() called before reset()");
    if (done_) {
        std::ostringstream msg;
        msg << "Sim.step() called after the episode's end (t_end " << t_ << ")";
        throw std::runtime_error(msg.str());
    }
    if (!is_valid(action)) {
        std::ostringstream msg;
        msg << "invalid action " << action << " for " << kProcessNames[pending_agent_] << " at k=" << k_ << ", tick "
            << t_ << " (frame " << frame_ << "): " << invalid_reason(action);
        throw std::invalid_argument(msg.str());
    }
    apply(int(action));
    return done_;
}

void Sim::apply(int action) {
    ++decisions_[pending_agent_];
    ++k_;
    pending_now_ = false;
    if (pending_kind_ == Kind::kFRReset) {
        allocate(action, pending_index_);
        n_boxes_ = pending_index_ + 1;
        if (pending_index_ + 1 < kSlots) {
            pend(kFR, Kind::kFRReset, pending_index_ + 1);
            return;
        }
        t_ = kFrameAtStart;
    } else {
        carry_out(pending_kind_, pending_index_, action);
        if (pending_kind_ == Kind::kFRSlot) ++fr_slot_;
        if (pending_kind_ == Kind::kPC) ++pc_conv_;
    }
    advance();
}

// A decision's effect on its unit (FR's slot, PC's conveyor `index`), where the tick is now.
void Sim::carry_out(Kind kind, int index, int action) {
    switch (kind) {
        case Kind::kFRReset:
            break;
        case Kind::kFRSlot:
            allocate(action, index);
            break;
        case Kind::kPR2Free:
            pr2_.flags.remove(kFree);
            if (pr2_.pos != action)
                move_robot(pr2_, action, kPR2MovePerStep);
            else
                pr2_.flags.add(kCanPick);
            pr2_.target = action;
            break;
        case Kind::kPR2Placed:
            pr2_.target = action;
            if (pr2_.pos != action) move_robot(pr2_, action, kPR2MovePerStep);
            break;
        case Kind::kPR1Free:
            pr1_.flags.remove(kFree);
            pr1_.scheduled = true;
            if (pr1_.pos != action)
                move_robot(pr1_, action, kPR1MovePerStep);
            else
                pr1_.flags.add(kCanPick);
            break;
        case Kind::kPR1Placed:
            pr1_.scheduled = true;
            if (pr1_.pos != action) move_robot(pr1_, action, kPR1MovePerStep);
            break;
        case Kind::kPC: {
            Conveyor& c = conveyors_[index];
            c.loading_type = action;
            int pieces = backlog_[action];
            loading_list_.push_back({action, pieces});
            loading_total_ += pieces;
            backlog_total_ -= pieces;
            --backlog_distinct_;
            backlog_[action] = 0;
            break;
        }
    }
}

bool Sim::run_until(int last_tick) {
    if (!is_reset_) throw std::runtime_error("Sim.run_until() called before reset()");
    if (done_) throw std::runtime_error("Sim.run_until() called after the episode's end");
    if (pending_now_) {
        if (pending_kind_ == Kind::kFRReset)
            throw std::runtime_error("Sim.run_until(): the four reset decisions come before sim time starts (§1): "
                                     "answer them with step()");
        DeferredDecision& d = deferred_[pending_agent_];
        d.waiting = true;
        d.kind = uint8_t(pending_kind_);
        d.index = pending_index_;
        d.k = k_;
        d.frame = frame_;
        d.mask = masks_[pending_agent_];
        ++k_;  // the deferred decision keeps its k; the next request gets the next one
        ++n_deferred_;
        pending_now_ = false;
    }
    last_tick_ = last_tick;
    advance();
    last_tick_ = INT_MAX;
    return done_;
}

void Sim::decide(int agent, int64_t action) {
    if (!is_reset_) throw std::runtime_error("Sim.decide() called before reset()");
    if (done_) throw std::runtime_error("Sim.decide() called after the episode's end");
    if (agent < 0 || agent >= 4) throw std::invalid_argument("Sim.decide(): agent must be 0..3");
    if (pending_now_ && pending_agent_ == agent) {
        if (pending_kind_ == Kind::kFRReset)
            throw std::runtime_error("Sim.decide(): the four reset decisions are answered with step()");
        if (!is_valid(action)) {
            std::ostringstream msg;
            msg << "invalid action " << action << " for " << kProcessNames[agent] << " at k=" << k_ << ", tick "
                << t_ << " (frame " << frame_ << "): " << invalid_reason(action);
            throw std::invalid_argument(msg.str());
        }
        ++decisions_[agent];
        ++k_;
        pending_now_ = false;
        carry_out(pending_kind_, pending_index_, int(action));
        if (pending_kind_ == Kind::kFRSlot) ++fr_slot_;
        if (pending_kind_ == Kind::kPC) ++pc_conv_;
        return;
    }
    DeferredDecision& d = deferred_[size_t(agent)];
    if (!d.waiting) {
        std::ostringstream msg;
        msg << "Sim.decide(): no decision of " << kProcessNames[agent] << " is pending or deferred";
        throw std::runtime_error(msg.str());
    }
    // masks only grow while their unit waits (only a unit's own decisions take its options away), so the
    // request's mask is the check
    if (action < 0 || action >= int64_t(d.mask.size()) || !d.mask[size_t(action)]) {
        std::ostringstream msg;
        msg << "invalid action " << action << " for " << kProcessNames[agent] << " at k=" << d.k << " (frame "
            << d.frame << ", deferred): valid actions:";
        for (size_t a = 0; a < d.mask.size(); ++a)
            if (d.mask[a]) msg << ' ' << a;
        throw std::invalid_argument(msg.str());
    }
    ++decisions_[agent];
    d.waiting = false;
    --n_deferred_;
    carry_out(Kind(d.kind), d.index, int(action));
}

void Sim::move_robot(Robot& robot, int to, int ticks_per_step) {
    robot.flags.add(kMoving);
    robot.w_move = ticks_per_step * std::abs(to - robot.pos);
    robot.pos = to;
}

void Sim::allocate(int ship, int slot) {
    allocated_[ship] = 1;
    masks_[kFR][ship] = 0;
    ++n_alloc_;
    unalloc_lines_ -= orders_.ship_lines[ship];
    unalloc_items_ -= orders_.ship_items[ship];
    for (const auto& [type, count] : orders_.need[ship]) {
        if (backlog_[type] == 0) ++backlog_distinct_;
        backlog_[type] += count;
        backlog_total_ += count;
    }
    Box& box = boxes_[slot];
    box.ship = ship;
    box.unsorted = orders_.need[ship];
    for (const auto& [type, count] : box.unsorted) box.remaining[type] = count;
    box.total = orders_.ship_items[ship];
    box.completed = false;
    box.swap_timer = 0;
}

// The master per-tick update (§5), resumable at every decision point.
void Sim::advance() {
    for (;;) {
        switch (stage_) {
            case Stage::kTickStart:
                if (t_ - kFrameAtStart >= kTickCap) {
                    std::ostringstream msg;
                    msg << "episode (seed " << seed_ << ") did not end within t_max = " << kTickCap
                        << " updates (tick " << t_ << ", " << n_sorted_ << "/" << orders_.n_items << " items sorted)";
                    throw std::runtime_error(msg.str());
                }
                if (t_ > last_tick_) return;  // run_until() stops here, between ticks
                if (skip_idle_ticks_ && !recording_ && n_deferred_ == 0) {
                    int quiet = std::min(quiet_ticks(), last_tick_ - t_ + 1);
                    if (quiet > 0) {
                        skip_ticks(quiet);
                        continue;
                    }
                }
                phi_ = (t_ % (kCarousel * kDwellTicks)) / kDwellTicks;
                fr_slot_ = fr_finished_ = 0;
                stage_ = Stage::kFR;
                [[fallthrough]];
            case Stage::kFR:
                if (fr_phase()) return;
                if (fr_finished_ == kSlots) {
                    done_ = true;
                    if (recording_) end_tick_events();
                    return;
                }
                stage_ = Stage::kPR2;
                [[fallthrough]];
            case Stage::kPR2:
                stage_ = Stage::kPR1;
                if (pr2_phase()) return;
                [[fallthrough]];
            case Stage::kPR1:
                stage_ = Stage::kPCMoveLoad;
                if (pr1_phase()) return;
                [[fallthrough]];
            case Stage::kPCMoveLoad:
                pc_move();
                pc_load();
                pc_conv_ = 0;
                stage_ = Stage::kPCSelect;
                [[fallthrough]];
            case Stage::kPCSelect:
                if (pc_select()) return;
                stage_ = Stage::kTickEnd;
                [[fallthrough]];
            case Stage::kTickEnd:
                if (recording_) end_tick_events();
                ++t_;
                stage_ = Stage::kTickStart;
                break;
        }
    }
}

// ---------------------------------------------------------------------------------------------------- FR (§6)

bool Sim::fr_phase() {
    for (; fr_slot_ < kSlots; ++fr_slot_) {
        Box& box = boxes_[fr_slot_];
        if (box.swap_timer > 0) {
            --box.swap_timer;
            continue;
        }
        if (!box.completed) continue;
        if (n_alloc_ == orders_.n_ship) {
            ++fr_finished_;
        } else if (!waits(kFR)) {  // while FR's controller owes a decision, a free slot waits for it
            pend(kFR, Kind::kFRSlot, fr_slot_);
            return true;
        }
    }
    return false;
}

// ---------------------------------------------------------------------------------------------------- robots

void Sim::tick_timers(Robot& robot, bool is_pr1) {
    if (robot.w_move > 0 || robot.w_rot > 0) {
        if (robot.w_move > 0 && --robot.w_move == 0) robot.flags.remove(kMoving);
        if (robot.w_rot > 0 && --robot.w_rot == 0) {
            if (robot.flags.has(kRotating1)) {
                robot.flags.remove(kRotating1);
                robot.dir = 3;
            } else {
                robot.flags.remove(kRotating2);
                robot.dir = 2;
            }
        }
        if (robot.w_move == 0 && robot.w_rot == 0) {
            bool has_next = is_pr1 ? robot.scheduled : robot.target != kNone;
            robot.flags.add(robot.dir == 3 ? kCanPlace : has_next ? kCanPick : kFree);
        }
    } else if (robot.w_pick > 0) {
        --robot.w_pick;
    } else if (robot.w_place > 0) {
        --robot.w_place;
    }
}

int Sim::place_time() {
    double noise = noise_.normalvariate(0.0, kNoiseSigma);
    int ticks = int(kPlaceTicks + noise * kNoiseTicksPerS);
    return ticks <= 0 ? kPlaceTicks : ticks;
}

bool Sim::pr2_candidate(int b) const {
    const Box& box = boxes_[b];
    if (box.completed) return false;
    for (const auto& line : box.unsorted)
        if (rot_[line.first] > 0) return true;
    return false;
}

// Writes mask[3] only when there is a candidate: a mask is rewritten only at its agent's decision.
bool Sim::pr2_candidates_to_mask() {
    if (rot_total_ == 0) return false;
    std::array<int8_t, kSlots> cands{};
    bool any = false;
    for (int b = 0; b < kSlots; ++b) {
        cands[b] = pr2_candidate(b);
        any |= cands[b] != 0;
    }
    if (any) std::copy(cands.begin(), cands.end(), masks_[kPR2].begin());
    return any;
}

void Sim::set_pr1_mask() {
    for (int c = 0; c < kConveyors; ++c) masks_[kPR1][c] = conveyors_[c].size() > 0;
}

bool Sim::pr2_phase() {
    Robot& r = pr2_;
    if (waits(kPR2)) return false;  // stopped where it asked for its decision
    if (!r.started) {
        if (r.start_countdown > 0)
            --r.start_countdown;
        else if (carousel_count_ > 0)
            r.started = true;
        return false;
    }
    tick_timers(r, false);
    if (r.flags.has(kFree)) {
        if (rot_ever_ && pr2_candidates_to_mask()) {
            pend(kPR2, Kind::kPR2Free, 0);
            return true;
        }
        r.target = kNone;
    } else if (r.flags.has(kCanPick)) {
        const Box& box = boxes_[r.pos];
        if (box.unsorted.empty()) {
            r.flags.replace(kCanPick, kFree);
        } else {
            int slot = slot_at(kPR2PickPosition[r.pos]);
            int y = carousel_[slot];
            if (y != kNone && box.needs(y)) {
                r.flags.replace(kCanPick, kPicking);
                r.w_pick = kPR2Pick;
                r.held = y;
                carousel_[slot] = kNone;
                --carousel_count_;
                --rot_[y];
                --rot_total_;
            }
        }
    } else if (r.flags.has(kPicking) && r.w_pick == 0) {
        r.flags.replace(kPicking, kRotating1);
        r.w_rot = kPR2Rotate;
        r.dir = 0;
    } else if (r.flags.has(kCanPlace)) {
        r.flags.replace(kCanPlace, kPlacing);
        r.w_place = place_time();
    } else if (r.flags.has(kPlacing) && r.w_place == 0) {
        Box& box = boxes_[r.pos];
        ++n_sorted_;
        for (auto it = box.unsorted.begin(); it != box.unsorted.end(); ++it) {
            if (it->first != r.held) continue;
            if (--it->second == 0) box.unsorted.erase(it);
            break;
        }
        --box.remaining[r.held];
        --box.total;
        r.held = kNone;
        if (box.unsorted.empty()) {
            box.completed = true;
            box.swap_timer = kSwapTicks;
        }
        r.flags.replace(kPlacing, kRotating2);
        r.w_rot = kPR2Rotate;
        r.dir = 1;
        if (pr2_candidates_to_mask()) {
            pend(kPR2, Kind::kPR2Placed, 0);
            return true;
        }
        r.target = kNone;
    }
    return false;
}

bool Sim::pr1_phase() {
    Robot& r = pr1_;
    if (waits(kPR1)) return false;  // stopped where it asked for its decision
    if (!r.started) {
        if (--r.start_countdown == 0) r.started = true;
        return false;
    }
    tick_timers(r, true);
    if (r.flags.has(kFree) && !r.scheduled) {
        if (n_conv_ > 0) {
            set_pr1_mask();
            pend(kPR1, Kind::kPR1Free, 0);
            return true;
        }
    } else if (r.flags.has(kCanPick)) {
        const Conveyor& c = conveyors_[r.pos];
        if (c.size() > 0 && c.xs[0] == kXEnd) {
            r.flags.replace(kCanPick, kPicking);
            r.w_pick = kPR1Pick;
            r.held = c.types[0];
        } else if (!r.scheduled) {
            r.flags.replace(kCanPick, kFree);
        }
    } else if (r.flags.has(kPicking) && r.w_pick == 0) {
        r.flags.replace(kPicking, kRotating1);
        r.w_rot = kPR1Rotate;
        r.dir = 0;
        Conveyor& c = conveyors_[r.pos];
        c.xs.erase(c.xs.begin());
        c.types.erase(c.types.begin());
        ++c.picked;
        --n_conv_;
    } else if (r.flags.has(kCanPlace) && carousel_[slot_at(kPR1PlacePosition)] == kNone) {
        r.flags.replace(kCanPlace, kPlacing);
        r.w_place = place_time();
        carousel_[slot_at(kPR1PlacePosition)] = r.held;
        ++carousel_count_;
    } else if (r.flags.has(kPlacing) && r.w_place == 0) {
        int placed = r.held;
        r.held = kNone;
        ++rot_[placed];
        ++rot_total_;
        rot_ever_ = true;
        r.flags.replace(kPlacing, kRotating2);
        r.w_rot = kPR1Rotate;
        r.dir = 1;
        r.scheduled = false;
        // [QUIRK] decide at once when the conveyor is empty or its head has the *same* type (§8.2 B.5)
        const Conveyor& c = conveyors_[r.pos];
        if ((c.size() == 0 || c.types[0] == placed) && n_conv_ > 0) {
            set_pr1_mask();
            pend(kPR1, Kind::kPR1Placed, 0);
            return true;
        }
    }
    return false;
}

// ---------------------------------------------------------------------------------------------------- PC (§7)

void Sim::pc_move() {
    if (!conv_ever_) return;
    for (Conveyor& c : conveyors_) {
        const int n = c.size();
        int i = packed_prefix(c);
        int prev1 = i >= 1 ? c.xs[i - 1] : INT32_MIN, prev2 = i >= 2 ? c.xs[i - 2] : INT32_MIN;
        const int lock = c.lock_x;
        for (; i < n; ++i) {
            // only the two items just downstream can hold x + 6 or x + 12 after moving
            const int x = c.xs[i];
            int nx = x;
            if (x != kXEnd) {
                int x1 = x + kConveyorSpeed;
                bool blocked = x1 > kXEnd || x1 == prev1 || x1 == prev2 || (x < lock && lock <= x1);
                if (!blocked) {
                    nx = x1;
                } else {
                    int x2 = x + kItemSpacing;
                    if (x2 <= kXEnd && !(x < lock && lock <= x2) && x2 != prev1 && x2 != prev2) nx = x2;
                }
            }
            c.xs[i] = nx;
            prev2 = prev1;
            prev1 = nx;
        }
    }
}

int Sim::batch_remaining(int type) const {
    for (const auto& batch : loading_list_)
        if (batch.type == type) return batch.remaining;
    return 0;
}

void Sim::pc_load() {
    n_loading_now_ = 0;
    for (Conveyor& c : conveyors_) {
        if (c.put_countdown > 0) --c.put_countdown;
        if (c.loading_type == kNone) continue;
        const int y = c.loading_type;
        loading_now_[n_loading_now_++] = y;
        if (c.put_countdown > 0) continue;
        const int xe = orders_.entry_x[y];
        if (c.size() > 0 && c.xs.back() <= xe) continue;  // an item at or upstream of the entry blocks loading
        c.xs.push_back(xe);
        c.types.push_back(y);
        if (c.lock_x == kUnlocked) c.lock_x = xe;
        ++n_conv_;
        conv_ever_ = true;
        auto batch = std::find_if(loading_list_.begin(), loading_list_.end(),
                                  [y](const LoadingBatch& b) { return b.type == y; });
        --batch->remaining;
        --loading_total_;
        int jitter = int(noise_.normalvariate(0.0, kNoiseSigma) * kNoiseTicksPerS);
        c.put_countdown = kPutTicks + jitter > 0 ? kPutTicks + jitter : kPutTicks;
        if (batch->remaining == 0) {
            loading_list_.erase(batch);
            c.loading_type = kNone;
            c.lock_x = kUnlocked;
            noise_.normalvariate(0.0, kNoiseSigma);  // [QUIRK] the dead changeover interval still draws (§7.4)
        }
    }
}

bool Sim::pc_select() {
    if (waits(kPC)) return false;  // PC's controller owes a decision: no conveyor gets a new type meanwhile
    for (; pc_conv_ < kConveyors; ++pc_conv_) {
        const Conveyor& c = conveyors_[pc_conv_];
        if (c.loading_type != kNone || c.put_countdown != 0 || backlog_total_ == 0) continue;
        bool any = false;
        for (int y = 0; y < orders_.n_type && !any; ++y) any = backlog_[y] > 0 && !is_loading_type(y);
        if (!any) continue;
        auto& mask = masks_[kPC];
        for (int y = 0; y < orders_.n_type; ++y) mask[y] = backlog_[y] > 0 && !is_loading_type(y);
        pend(kPC, Kind::kPC, pc_conv_);
        return true;
    }
    return false;
}

// types recorded in this tick's loading step (§7.3 step 4)
bool Sim::is_loading_type(int type) const {
    for (int i = 0; i < n_loading_now_; ++i)
        if (loading_now_[i] == type) return true;
    return false;
}

// ---------------------------------------------------------------------------------------------------- payloads

int Sim::head_run(const Conveyor& c) const {
    int run = 0;
    while (run < c.size() && c.types[run] == c.types[0]) ++run;
    return run;
}

void Sim::backlog_by_location(int* pieces, bool exclude_now, bool exclude_current) const {
    std::fill(pieces, pieces + kLocations, 0);
    for (int y = 0; y < orders_.n_type; ++y) {
        if (backlog_[y] == 0) continue;
        if (exclude_now && is_loading_type(y)) continue;
        if (exclude_current) {
            bool current = false;
            for (const Conveyor& c : conveyors_) current |= c.loading_type == y;
            if (current) continue;
        }
        pieces[orders_.location[y]] += backlog_[y];
    }
}

void Sim::fr_obs(double* out) const {
    int distinct = 0, unsorted = 0;
    for (int b = 0; b < n_boxes_; ++b) {
        unsorted += boxes_[b].total;
        for (const auto& line : boxes_[b].unsorted) {
            bool earlier = false;
            for (int e = 0; e < b && !earlier; ++e) earlier = boxes_[e].needs(line.first);
            distinct += !earlier;
        }
    }
    out[0] = distinct;
    out[1] = unsorted;
    out[2] = backlog_distinct_;
    out[3] = backlog_total_;
    out[4] = (orders_.n_ship - n_alloc_) / 5.0;
    out[5] = unalloc_lines_ / 20.0;
    out[6] = unalloc_items_ / 20.0;
}

void Sim::pc_conveyor_block(double* out) const {
    for (const Conveyor& c : conveyors_) {
        if (c.size() == 0) {
            out[0] = out[1] = out[2] = 0.0;
        } else {
            out[0] = norm_x(c.xs.back());
            out[1] = norm_x(c.xs.front());
            out[2] = c.size();
        }
        out += 3;
    }
}

// [QUIRK] the location comes from the global first element of the loading list (§14.2 Q7)
void Sim::pc_loading_block(double* out, int blanked) const {
    for (int j = 0; j < kConveyors; ++j) {
        const Conveyor& c = conveyors_[j];
        if (j == blanked || c.loading_type == kNone) {
            out[2 * j] = out[2 * j + 1] = 0.0;
        } else {
            out[2 * j] = orders_.location[loading_list_.front().type];
            out[2 * j + 1] = batch_remaining(c.loading_type);
        }
    }
}

void Sim::pr1_obs(double* out, bool with_backlog) const {
    out[0] = pr1_.pos;
    out[1] = pr1_.dir;
    out[2] = rot_total_;
    for (int j = 0; j < kConveyors; ++j) {
        const Conveyor& c = conveyors_[j];
        double* o = out + 3 + 4 * j;
        if (c.size() == 0) {
            o[0] = -20.0, o[1] = 0.0, o[2] = -20.0, o[3] = 0.0;
        } else {
            int run = head_run(c);
            o[0] = norm_x(c.xs.front()), o[1] = run, o[2] = norm_x(c.xs.back()), o[3] = c.size() - run;
        }
    }
    for (int j = 0; j < kConveyors; ++j) {
        const Conveyor& c = conveyors_[j];
        double* o = out + 15 + 2 * j;
        if (c.loading_type == kNone) {
            o[0] = -10.0, o[1] = 0.0;
        } else {
            o[0] = norm_x(c.lock_x), o[1] = batch_remaining(c.loading_type);
        }
    }
    if (with_backlog) {
        int pieces[kLocations];
        backlog_by_location(pieces, false, true);
        for (int L = 0; L < kLocations; ++L) out[21 + L] = pieces[L];
    }
}

void Sim::pr2_header(double* out) const {
    out[0] = (n_sorted_ - 100) / 20.0;
    out[1] = pr2_.pos * 2 - 4;
    out[2] = pr2_.dir * 2 - 4;
}

void Sim::observation(double* out) const {
    switch (pending_agent_) {
        case kFR: fr_obs(out); break;
        case kPC: {
            out[0] = pending_index_;
            pc_conveyor_block(out + 1);
            int pieces[kLocations];
            backlog_by_location(pieces, true, false);
            for (int L = 0; L < kLocations; ++L) {
                out[10 + 2 * L] = pieces[L];
                out[11 + 2 * L] = pieces[L] > 0 ? 1.0 : 0.0;  // [QUIRK] "types per location" is always 1 (Q6)
            }
            pc_loading_block(out + 22, pending_index_);
            break;
        }
        case kPR1: pr1_obs(out, true); break;
        case kPR2: {
            pr2_header(out);
            double* o = out + 3;
            for (int b = 0; b < kSlots; ++b, o += 29) {
                const Box& box = boxes_[b];
                bool cand = pr2_candidate(b);
                for (int p = 0; p < kCarousel; ++p) {
                    int y = carousel_[slot_at(p)];
                    o[p] = cand && y != kNone && box.needs(y) ? 1.0 : -1.0;
                }
                o[28] = box.total;
            }
            break;
        }
    }
}

void Sim::actor_input(double* out) const {
    observation(out);
    const int obs = kObsDims[pending_agent_];
    const auto& mask = masks_[pending_agent_];
    for (size_t a = 0; a < mask.size(); ++a) out[obs + a] = mask[a];
    out[obs + mask.size()] = frame_ / kFrameScale;
}

void Sim::global_state(double* out) const {
    out[0] = pending_agent_ == kPC ? pending_index_ : -1.0;
    out[1] = pending_agent_;
    out[2] = t_ / kFrameScale;
    double* o = out + 3;
    for (const auto& mask : masks_)
        for (int8_t m : mask) *o++ = m;
    fr_obs(o);
    o += 7;
    if (backlog_total_ == 0) {
        std::fill(o, o + 27, 0.0);  // [QUIRK] blank whenever the backlog is empty (Q9)
    } else {
        pc_conveyor_block(o);
        int pieces[kLocations];
        backlog_by_location(pieces, false, true);
        for (int L = 0; L < kLocations; ++L) {
            o[9 + 2 * L] = pieces[L];
            o[10 + 2 * L] = pieces[L] > 0 ? 1.0 : 0.0;
        }
        pc_loading_block(o + 21, 2);  // [QUIRK] a stale loop index always blanks conveyor 2 (Q8)
    }
    o += 27;
    pr1_obs(o, false);
    o += 21;
    pr2_header(o);
    o += 3;
    // [QUIRK] the critic's carousel picture uses ±5, with special fills before the first rot item (Q10)
    for (int b = 0; b < kSlots; ++b, o += 29) {
        if (n_boxes_ < kSlots) {
            std::fill(o, o + 28, -1.0);
            o[28] = 0.0;
        } else if (!rot_ever_) {
            std::fill(o, o + 28, -5.0);
            o[28] = 0.0;
        } else {
            const Box& box = boxes_[b];
            if (!pr2_candidate(b)) {
                std::fill(o, o + 28, -1.0);
            } else {
                for (int p = 0; p < kCarousel; ++p) {
                    int y = carousel_[slot_at(p)];
                    o[p] = y != kNone && box.needs(y) ? 5.0 : -5.0;
                }
            }
            o[28] = box.total;
        }
    }
}

void Sim::rule_features(double* out, int row_stride) const {
    const auto& mask = masks_[pending_agent_];
    switch (pending_agent_) {
        case kFR: {
            for (int s = 0; s < orders_.n_ship; ++s) {
                if (!mask[s]) continue;
                int shared = 0;
                for (const auto& line : orders_.need[s]) {
                    bool in_open = false;
                    for (int b = 0; b < n_boxes_ && !in_open; ++b)
                        in_open = !boxes_[b].completed && boxes_[b].needs(line.first);
                    shared += in_open;
                }
                double* row = out + s * row_stride;
                row[0] = orders_.ship_items[s];
                row[1] = orders_.ship_lines[s];
                row[2] = shared;
                row[3] = orders_.ship_lines[s] - shared;
            }
            break;
        }
        case kPC:
            for (int y = 0; y < orders_.n_type; ++y) {
                if (!mask[y]) continue;
                out[y * row_stride] = backlog_[y];
                out[y * row_stride + 1] = storage_distance(orders_.location[y]);
            }
            break;
        case kPR1:
            for (int c = 0; c < kConveyors; ++c) {
                if (!mask[c]) continue;
                out[c * row_stride] = head_run(conveyors_[c]);
                out[c * row_stride + 1] = kXEnd - conveyors_[c].xs.front();
            }
            break;
        case kPR2:
            for (int b = 0; b < kSlots; ++b) {
                if (!mask[b]) continue;
                out[b * row_stride] = boxes_[b].total;
                out[b * row_stride + 1] = std::abs(b - pr2_.pos);
            }
            break;
    }
}

// ---------------------------------------------------------------------------------------------------- skipping
//
// A tick is quiet when every phase would only count a timer down or move conveyor items by +12 px, with no
// decision, no noise draw and no other change of state. quiet_ticks() bounds the run of quiet ticks starting at
// t (0 when this tick must run normally); skip_ticks(n) applies n of them at once. Each bound below names the
// first tick that is not quiet for that unit.

namespace {

constexpr int kForever = INT_MAX;

// Timers count down without reaching 0 (reaching 0 adds a flag or lets an action run in the same tick).
int timer_quiet_ticks(const Robot& r) {
    if (r.w_move > 0 || r.w_rot > 0) {
        int bound = kForever;
        if (r.w_move > 0) bound = std::min(bound, r.w_move - 1);
        if (r.w_rot > 0) bound = std::min(bound, r.w_rot - 1);
        return bound;
    }
    if (r.w_pick > 0) return r.w_pick - 1;
    if (r.w_place > 0) return r.w_place - 1;
    return kForever;
}

void count_timers_down(Robot& r, int n) {
    if (r.w_move > 0 || r.w_rot > 0) {
        if (r.w_move > 0) r.w_move -= n;
        if (r.w_rot > 0) r.w_rot -= n;
    } else if (r.w_pick > 0) {
        r.w_pick -= n;
    } else if (r.w_place > 0) {
        r.w_place -= n;
    }
}

}  // namespace

// Ticks from t until the first tick at which the slot at carousel `position` satisfies `condition` (the carousel
// only turns meanwhile: one slot further every 20 ticks).
template <typename Condition>
int Sim::ticks_until_slot(int position, Condition condition) const {
    int slot = ((position - (t_ % (kCarousel * kDwellTicks)) / kDwellTicks) % kCarousel + kCarousel) % kCarousel;
    if (condition(carousel_[slot])) return 0;
    const int first_step = kDwellTicks - t_ % kDwellTicks;
    for (int m = 0; m < kCarousel; ++m) {
        slot = slot == 0 ? kCarousel - 1 : slot - 1;
        if (condition(carousel_[slot])) return first_step + kDwellTicks * m;
    }
    return kForever;
}

int Sim::robot_quiet_ticks(const Robot& r, bool is_pr1) const {
    if (is_pr1 && !r.started) return r.start_countdown - 1;
    if (!is_pr1 && !r.started) return r.start_countdown > 0 || carousel_count_ > 0 ? 0 : kForever;
    const int timers = timer_quiet_ticks(r);
    if (is_pr1) {
        if (r.flags.has(kFree) && !r.scheduled) return n_conv_ > 0 ? 0 : timers;
        if (r.flags.has(kCanPick)) {
            const Conveyor& c = conveyors_[r.pos];
            // the head's arrival at 82 is bounded by the conveyor's free run (conveyor_quiet_ticks)
            return (c.size() > 0 && c.xs[0] == kXEnd) || !r.scheduled ? 0 : timers;
        }
        if (r.flags.has(kPicking) && r.w_pick == 0) return 0;
        if (r.flags.has(kCanPlace)) {
            int wait = ticks_until_slot(kPR1PlacePosition, [](int y) { return y == kNone; });
            return std::min(timers, wait);
        }
        if (r.flags.has(kPlacing) && r.w_place == 0) return 0;
        return timers;
    }
    if (r.flags.has(kFree)) {
        if (!rot_ever_ || rot_total_ == 0) return timers;
        for (int b = 0; b < kSlots; ++b)
            if (pr2_candidate(b)) return 0;
        return timers;
    }
    if (r.flags.has(kCanPick)) {
        const Box& box = boxes_[r.pos];
        if (box.unsorted.empty()) return 0;
        int wait = ticks_until_slot(kPR2PickPosition[r.pos], [&](int y) { return y != kNone && box.needs(y); });
        return std::min(timers, wait);
    }
    if (r.flags.has(kPicking) && r.w_pick == 0) return 0;
    if (r.flags.has(kCanPlace)) return 0;
    if (r.flags.has(kPlacing) && r.w_place == 0) return 0;
    return timers;
}

int Sim::conveyor_quiet_ticks(const Conveyor& c, bool pc_has_candidates) const {
    const int n = c.size();
    // an item upstream of the lock could be stopped by it: never happens (§7.2), but then go tick by tick
    if (n > 0 && c.xs.back() < c.lock_x && c.lock_x != kUnlocked) return 0;
    const int packed = packed_prefix(c);
    int bound = kForever;
    if (packed < n) {
        // every unpacked item moves +12 while the first one has >= 18 px to its stop (the packed tail, or 82)
        const int stop = packed > 0 ? c.xs[packed - 1] : kXEnd + kItemSpacing;
        const int gap = stop - c.xs[packed];
        bound = gap >= 18 ? (gap - 18) / kConveyorSpeed + 1 : 0;
    }
    if (c.put_countdown > 0) return std::min(bound, c.put_countdown - 1);
    if (c.loading_type != kNone) {
        // a put is tried every tick, after the move: quiet while the tail stays at or upstream of the entry
        if (n == 0) return 0;
        const int entry = orders_.entry_x[c.loading_type], tail = c.xs.back();
        if (packed == n) return tail > entry ? 0 : bound;
        if (tail + kConveyorSpeed > entry) return 0;
        return std::min(bound, (entry - tail) / kConveyorSpeed);
    }
    return pc_has_candidates ? 0 : bound;
}

int Sim::quiet_ticks() const {
    int bound = kTickCap - (t_ - kFrameAtStart);  // the cap check runs at the tick after a skip
    int finished = 0;
    for (const Box& box : boxes_) {
        if (box.swap_timer > 0) {
            bound = std::min(bound, box.swap_timer);
        } else if (box.completed) {
            if (n_alloc_ < orders_.n_ship) return 0;
            ++finished;
        }
    }
    if (finished == kSlots) return 0;
    bound = std::min(bound, robot_quiet_ticks(pr2_, false));
    if (bound == 0) return 0;
    bound = std::min(bound, robot_quiet_ticks(pr1_, true));
    if (bound == 0) return 0;
    bool pc_has_candidates = false;
    for (int y = 0; y < orders_.n_type && !pc_has_candidates && backlog_total_ > 0; ++y) {
        if (backlog_[y] == 0) continue;
        bool loading = false;
        for (const Conveyor& c : conveyors_) loading |= c.loading_type == y;
        pc_has_candidates = !loading;
    }
    for (const Conveyor& c : conveyors_) {
        bound = std::min(bound, conveyor_quiet_ticks(c, pc_has_candidates));
        if (bound == 0) return 0;
    }
    return bound;
}

void Sim::skip_ticks(int n) {
    for (Box& box : boxes_)
        if (box.swap_timer > 0) box.swap_timer -= n;
    if (pr2_.started) {
        count_timers_down(pr2_, n);
        if (pr2_.flags.has(kFree)) pr2_.target = kNone;
    }
    if (pr1_.started)
        count_timers_down(pr1_, n);
    else
        pr1_.start_countdown -= n;
    for (Conveyor& c : conveyors_) {
        if (c.put_countdown > 0) c.put_countdown -= n;
        for (int i = packed_prefix(c); i < c.size(); ++i) c.xs[i] += kConveyorSpeed * n;
    }
    t_ += n;
}

// ---------------------------------------------------------------------------------------------------- events

void Sim::status_of_units(std::array<std::pair<uint8_t, uint8_t>, 9>& out) const {
    for (int b = 0; b < kSlots; ++b) {
        const Box& box = boxes_[b];
        out[b] = box.swap_timer > 0 ? std::make_pair(uint8_t(kSwapping), uint8_t(kBoxSwap))
                 : !box.completed   ? std::make_pair(uint8_t(kWorking), uint8_t(kNoReason))
                                    : std::make_pair(uint8_t(kIdle), uint8_t(kNoReason));
    }
    for (int j = 0; j < kConveyors; ++j) {
        const Conveyor& c = conveyors_[j];
        std::pair<uint8_t, uint8_t> s{kIdle, kNoReason};
        if (c.loading_type != kNone) {
            bool blocked = c.put_countdown == 0 && c.size() > 0 && c.xs.back() <= orders_.entry_x[c.loading_type];
            s = blocked ? std::make_pair(uint8_t(kBlocked), uint8_t(kUpstreamItem))
                        : std::make_pair(uint8_t(kLoading), uint8_t(kNoReason));
        } else if (c.size() > 0) {
            s = {kWorking, kNoReason};
        }
        out[kSlots + j] = s;
    }
    const Robot& r1 = pr1_;
    std::pair<uint8_t, uint8_t> s1{kWorking, kNoReason};
    if (!r1.started) {
        s1 = {kIdle, kNotStarted};
    } else if (r1.flags.has(kCanPick) &&
               !(conveyors_[r1.pos].size() > 0 && conveyors_[r1.pos].xs[0] == kXEnd)) {
        s1 = {kWaiting, kPickPoint};
    } else if (r1.flags.has(kCanPlace) && carousel_[slot_at(kPR1PlacePosition)] != kNone) {
        s1 = {kWaiting, kCarouselTaken};
    } else if (r1.flags.has(kFree)) {
        s1 = {kIdle, kNoReason};
    }
    out[7] = s1;
    const Robot& r2 = pr2_;
    std::pair<uint8_t, uint8_t> s2{kWorking, kNoReason};
    if (!r2.started) {
        s2 = {kIdle, kNotStarted};
    } else if (r2.flags.has(kCanPick)) {
        int y = carousel_[slot_at(kPR2PickPosition[r2.pos])];
        if (!(y != kNone && boxes_[r2.pos].needs(y))) s2 = {kWaiting, kCarouselTaken};
    } else if (r2.flags.has(kFree)) {
        s2 = {kIdle, kNoReason};
    }
    out[8] = s2;
    // a unit whose decision is deferred waits for its controller, whatever it was doing
    const std::pair<uint8_t, uint8_t> waiting{kWaiting, kController};
    if (waits(kFR)) out[deferred_[kFR].index] = waiting;
    if (waits(kPC)) out[kSlots + deferred_[kPC].index] = waiting;
    if (waits(kPR1)) out[7] = waiting;
    if (waits(kPR2)) out[8] = waiting;
}

void Sim::end_tick_events() {
    static constexpr uint8_t kUnitProcess[9] = {kProcFR, kProcFR, kProcFR, kProcFR, kProcPC,
                                                kProcPC, kProcPC, kProcPR1, kProcPR2};
    static constexpr uint8_t kUnitIndex[9] = {0, 1, 2, 3, 0, 1, 2, 0, 0};
    std::array<std::pair<uint8_t, uint8_t>, 9> now;
    status_of_units(now);
    for (int u = 0; u < 9; ++u) {
        if (have_last_status_ && now[u] == last_status_[u]) continue;
        events_.push_back({t_, kUnitProcess[u], kUnitIndex[u], now[u].first, now[u].second});
    }
    last_status_ = now;
    have_last_status_ = true;
}

void Sim::set_event_recording(bool on) { recording_ = on; }

std::vector<Event> Sim::drain_events() {
    std::vector<Event> out;
    out.swap(events_);
    return out;
}

}  // namespace aope

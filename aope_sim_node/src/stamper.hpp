// The recorder's per-message work on the decision messages (requests, answers, applied decisions): recognise each
// message's layout among those registered, read its episode uid and decision fields, and stamp it with the sim
// tick of aope_sim_node.recording.stamps.decision_ticks — for an answer, the tick of its pending request. Plain C++, no
// Python: the binding releases the GIL while it runs, so the simulator's thread of a composed recorder goes on.
// What it knows of the byte layout comes from Python: the columns of the fields it reads at construction (from the
// codec's WIRE_FIELDS), each layout's CDR prefix when it is registered (aope_interfaces_py.wire_layout).
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <unordered_map>
#include <vector>

namespace aope {

enum class DecisionKind : int { request = 0, action = 1, applied = 2 };

// Where the fields read lie in a message's float64 data (column indices), for one kind: agent and frame are read of
// requests and applied decisions only.
struct DecisionColumns {
    size_t wire_version = 0, run = 0, episode = 0, seed = 0, k = 0;
    size_t agent = 0, frame = 0;
};

// A Float64MultiArray layout the Python side parsed and validated: the CDR prefix (header, dims, data length)
// compared under a mask that is 0 on padding bytes, and the byte offsets of the doubles read.
struct DecisionLayout {
    size_t message_bytes = 0;
    std::vector<uint8_t> prefix;
    std::vector<uint8_t> mask;
    DecisionKind kind = DecisionKind::request;
    size_t wire_version = 0, run = 0, episode = 0, seed = 0, k = 0;
    size_t agent = 0, frame = 0;  // requests and applied decisions only
};

class DecisionStamper {
public:
    // The tick rule's exception: `reset_agent`'s decisions k < reset_decisions happen at tick 0. `columns`: per kind
    // (request, action, applied), where its fields lie in the data.
    DecisionStamper(int64_t reset_agent, int64_t reset_decisions, double wire_version,
                    std::array<DecisionColumns, 3> columns);

    // Register a validated layout of `kind`: its CDR prefix (the bytes before the data) and the mask of its
    // significant bytes; std::invalid_argument when they differ in length or a field lies outside the message.
    void add_layout(size_t message_bytes, const std::vector<uint8_t>& prefix, const std::vector<uint8_t>& mask,
                    DecisionKind kind);
    void clear_layouts() { layouts_.clear(); }

    // The registered layout of one message, or nullptr (unknown, or of another wire version).
    const DecisionLayout* match(const uint8_t* data, size_t size) const;

    // Stamp a matched message: writes its uid[3] (run, episode, seed) and tick; answers take their request's tick
    // (-1 when that request was never seen). Requests are pending until their decision is applied, then kept among
    // the recently applied ones: a standalone recorder can receive the simulator's decision_applied before the
    // agent's answer it applied (two publishers), and a late duplicate answer is still its decision's. False, with
    // nothing written, when a field is not an integer in the int64 range (the message is left to the Python path).
    bool stamp(const DecisionLayout& layout, const uint8_t* data, int64_t* uid, int64_t* tick);

    size_t pending_requests() const { return request_ticks_.size(); }

    // How many applied decisions a generation of the recently applied ones holds (two generations are kept): an
    // answer comes at most a reader queue (1000 messages) after its decision_applied. 2^16 held ~10 MB, filled
    // over ~200 LM episodes of a recording; 2^13 (~13 LM episodes) hold ~1.3 MB.
    static constexpr size_t kAppliedGeneration = size_t{1} << 13;

private:
    using Key = std::array<int64_t, 4>;  // run, episode, seed, k
    struct KeyHash {
        size_t operator()(const Key& key) const;
    };
    int64_t reset_agent_, reset_decisions_;
    double wire_version_;
    std::array<DecisionColumns, 3> columns_;
    std::unordered_map<size_t, std::vector<DecisionLayout>> layouts_;  // by message size
    using Ticks = std::unordered_map<Key, int64_t, KeyHash>;
    Ticks request_ticks_;
    Ticks applied_ticks_, older_applied_ticks_;  // the recently applied decisions, newest generation first
    void remember_applied(const Key& key, int64_t tick);
    int64_t answer_tick(const Key& key) const;
};

}  // namespace aope

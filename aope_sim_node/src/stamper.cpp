#include "stamper.hpp"

#include <cmath>
#include <cstring>
#include <initializer_list>
#include <stdexcept>
#include <string>
#include <utility>

namespace aope {

namespace {

double read_double(const uint8_t* data, size_t offset) {
    double value;
    std::memcpy(&value, data + offset, sizeof value);  // the doubles of a CDR payload need not be aligned
    return value;
}

bool read_integer(const uint8_t* data, size_t offset, int64_t* out) {
    const double value = read_double(data, offset);
    if (!(value >= -9.2e18 && value <= 9.2e18) || value != std::floor(value)) return false;
    *out = static_cast<int64_t>(value);
    return true;
}

}  // namespace

size_t DecisionStamper::KeyHash::operator()(const Key& key) const {
    uint64_t hash = 0x9E3779B97F4A7C15ull;
    for (int64_t part : key) hash = (hash ^ static_cast<uint64_t>(part)) * 0x100000001B3ull;
    return static_cast<size_t>(hash ^ (hash >> 29));
}

DecisionStamper::DecisionStamper(int64_t reset_agent, int64_t reset_decisions, double wire_version,
                                 std::array<DecisionColumns, 3> columns)
    : reset_agent_(reset_agent), reset_decisions_(reset_decisions), wire_version_(wire_version), columns_(columns) {}

void DecisionStamper::add_layout(size_t message_bytes, const std::vector<uint8_t>& prefix,
                                 const std::vector<uint8_t>& mask, DecisionKind kind) {
    if (prefix.size() != mask.size() || prefix.size() > message_bytes)
        throw std::invalid_argument("DecisionStamper.add_layout: prefix and mask must be equally long, within the "
                                    "message");
    DecisionLayout layout;
    layout.message_bytes = message_bytes;
    layout.kind = kind;
    layout.mask = mask;
    for (size_t i = 0; i < prefix.size(); ++i) layout.prefix.push_back(prefix[i] & mask[i]);
    const DecisionColumns& columns = columns_[static_cast<size_t>(kind)];
    std::vector<std::pair<size_t, size_t*>> fields = {
        {columns.wire_version, &layout.wire_version}, {columns.run, &layout.run}, {columns.episode, &layout.episode},
        {columns.seed, &layout.seed}, {columns.k, &layout.k}};
    if (kind != DecisionKind::action) fields.insert(fields.end(), {{columns.agent, &layout.agent},
                                                                   {columns.frame, &layout.frame}});
    for (auto [column, offset] : fields) {
        *offset = prefix.size() + 8 * column;
        if (*offset + 8 > message_bytes)
            throw std::invalid_argument("DecisionStamper.add_layout: column " + std::to_string(column) +
                                        " lies outside the message's " + std::to_string(message_bytes) + " bytes");
    }
    layouts_[message_bytes].push_back(std::move(layout));
}

const DecisionLayout* DecisionStamper::match(const uint8_t* data, size_t size) const {
    const auto found = layouts_.find(size);
    if (found == layouts_.end()) return nullptr;
    for (const DecisionLayout& layout : found->second) {
        // a branch-free pass over the whole prefix vectorises; layouts of one size rarely differ
        uint8_t differs = 0;
        for (size_t i = 0; i < layout.prefix.size(); ++i) differs |= (data[i] & layout.mask[i]) ^ layout.prefix[i];
        if (!differs) return read_double(data, layout.wire_version) == wire_version_ ? &layout : nullptr;
    }
    return nullptr;
}

bool DecisionStamper::stamp(const DecisionLayout& layout, const uint8_t* data, int64_t* uid, int64_t* tick) {
    Key key;
    if (!read_integer(data, layout.run, &key[0]) || !read_integer(data, layout.episode, &key[1]) ||
        !read_integer(data, layout.seed, &key[2]) || !read_integer(data, layout.k, &key[3]))
        return false;
    int64_t decision_tick;
    if (layout.kind == DecisionKind::action) {
        decision_tick = answer_tick(key);
    } else {
        int64_t agent, frame;
        if (!read_integer(data, layout.agent, &agent) || !read_integer(data, layout.frame, &frame)) return false;
        decision_tick = agent == reset_agent_ && key[3] < reset_decisions_ ? 0 : frame;
        if (layout.kind == DecisionKind::request) {
            request_ticks_[key] = decision_tick;
        } else {
            request_ticks_.erase(key);
            remember_applied(key, decision_tick);
        }
    }
    uid[0] = key[0];
    uid[1] = key[1];
    uid[2] = key[2];
    *tick = decision_tick;
    return true;
}

void DecisionStamper::remember_applied(const Key& key, int64_t tick) {
    if (applied_ticks_.size() >= kAppliedGeneration) {  // bounded: the oldest generation is forgotten
        older_applied_ticks_ = std::move(applied_ticks_);
        applied_ticks_ = Ticks();
    }
    applied_ticks_[key] = tick;
}

int64_t DecisionStamper::answer_tick(const Key& key) const {
    for (const Ticks* ticks : {&request_ticks_, &applied_ticks_, &older_applied_ticks_}) {
        const auto found = ticks->find(key);
        if (found != ticks->end()) return found->second;
    }
    return -1;
}

}  // namespace aope

#include "records.hpp"

#include <algorithm>
#include <cstring>

namespace aope {

namespace {

constexpr uint64_t kExponentBits = 0x7ff0000000000000ULL;

// True when one of the n doubles is NaN or ±inf (all exponent bits set). Branch-free, so it vectorises.
bool any_non_finite(const double* values, size_t n) {
    uint64_t non_finite = 0;
    for (size_t j = 0; j < n; ++j) {
        uint64_t bits;
        std::memcpy(&bits, values + j, sizeof bits);
        non_finite |= static_cast<uint64_t>((bits & kExponentBits) == kExponentBits);
    }
    return non_finite != 0;
}

}  // namespace

NonFiniteValue fill_float64_payloads(uint8_t* out, ptrdiff_t out_stride, const uint8_t* payload_template,
                                     size_t payload_bytes, std::vector<Float64Field> fields, const int64_t* rows,
                                     int64_t m) {
    std::sort(fields.begin(), fields.end(),
              [](const Float64Field& a, const Float64Field& b) { return a.payload_offset < b.payload_offset; });
    // the template bytes between the fields (prefix, wire version, constant columns), as (offset, length)
    std::vector<std::pair<size_t, size_t>> gaps;
    size_t position = 0;
    for (const Float64Field& field : fields) {
        if (field.payload_offset > position) gaps.emplace_back(position, field.payload_offset - position);
        position = field.payload_offset + 8 * field.width;
    }
    if (payload_bytes > position) gaps.emplace_back(position, payload_bytes - position);

    NonFiniteValue found;
    for (int64_t i = 0; i < m; ++i) {
        uint8_t* payload = out + i * out_stride;
        for (const auto& [offset, length] : gaps) std::memcpy(payload + offset, payload_template + offset, length);
        for (const Float64Field& field : fields) {
            const double* source = field.values + rows[i] * static_cast<int64_t>(field.width);
            std::memcpy(payload + field.payload_offset, source, 8 * field.width);
            if (any_non_finite(source, field.width)) {
                for (size_t j = 0; j < field.width; ++j) {
                    if (any_non_finite(source + j, 1)) {
                        found.message = i;
                        found.payload_offset = field.payload_offset + 8 * j;
                        return found;
                    }
                }
            }
        }
    }
    return found;
}

void fill_message_headers(uint8_t* out, ptrdiff_t out_stride, size_t record_bytes, uint16_t channel_id,
                          uint32_t first_sequence, const uint64_t* log_times, const uint64_t* publish_times,
                          int64_t m) {
    static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__, "MCAP records are little endian");
    const uint64_t length = record_bytes - 9;  // after the opcode and the length field
    for (int64_t i = 0; i < m; ++i) {
        uint8_t* header = out + i * out_stride;
        const uint32_t sequence = first_sequence + static_cast<uint32_t>(i);
        header[0] = 0x05;
        std::memcpy(header + 1, &length, 8);
        std::memcpy(header + 9, &channel_id, 2);
        std::memcpy(header + 11, &sequence, 4);
        std::memcpy(header + 15, log_times + i, 8);
        std::memcpy(header + 23, publish_times + i, 8);
    }
}

}  // namespace aope

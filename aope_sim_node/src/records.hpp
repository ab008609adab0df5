// MCAP Message records built straight into a bag writer's chunk memory: their headers, and the CDR payloads of
// float64-array messages (the headless collector's hot loop: ~140 MB per bag). Plain C++, no Python: the
// bindings release the GIL around these, so the bag writer's compression threads build their own chunks in
// parallel.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

namespace aope {

// One numeric field of a block: message i takes the `width` doubles of source row rows[i].
struct Float64Field {
    size_t payload_offset;  // byte offset of the field's first double in the CDR payload
    size_t width;
    const double* values;   // row r starts at values + r * width (C-contiguous [n_rows, width])
};

// The first non-finite value met, or message -1 when every value is finite.
struct NonFiniteValue {
    int64_t message = -1;   // index into rows
    size_t payload_offset = 0;
};

// For i in 0..m-1, writes payload i at out + i * out_stride: the bytes of `payload_template` (payload_bytes long)
// wherever no field lies, and each field's doubles of row rows[i]. Checks every copied double as it goes and
// stops at the first non-finite one (payloads before it are complete). Fields must not overlap and must lie
// inside the payload; rows must be valid row indices (the binding checks both).
NonFiniteValue fill_float64_payloads(uint8_t* out, ptrdiff_t out_stride, const uint8_t* payload_template,
                                     size_t payload_bytes, std::vector<Float64Field> fields, const int64_t* rows,
                                     int64_t m);

// For i in 0..m-1, writes the 31-byte header of an MCAP Message record of record_bytes at out + i * out_stride:
// opcode 0x05, uint64 record length (record_bytes - 9), uint16 channel id, uint32 sequence (first_sequence + i),
// uint64 log time, uint64 publish time, all little endian. The payloads that follow are left alone.
void fill_message_headers(uint8_t* out, ptrdiff_t out_stride, size_t record_bytes, uint16_t channel_id,
                          uint32_t first_sequence, const uint64_t* log_times, const uint64_t* publish_times,
                          int64_t m);

}  // namespace aope

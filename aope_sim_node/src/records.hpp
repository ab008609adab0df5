// CDR payloads of float64-array messages, built straight into a bag writer's record rows (the headless
// collector's hot loop: ~140 MB per bag). Plain C++, no Python: the binding releases the GIL around it, so
// the bag writer's compression threads build their own chunks in parallel.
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

}  // namespace aope

// The counter-based generator of aope_sim_node/sim/counter_rng.py, bit for bit: a draw depends only on its key
// (episode seed, agent, k, stream), so the built-in `random:N` policy equals the Python one.
#pragma once

#include <cstdint>

namespace aope {

inline uint64_t splitmix_mix(uint64_t z) {
    z += 0x9E3779B97F4A7C15ull;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

inline uint64_t counter_hash(int64_t seed, int64_t agent, int64_t k, int64_t stream) {
    uint64_t h = splitmix_mix(uint64_t(seed));
    h = splitmix_mix(h ^ uint64_t(agent));
    h = splitmix_mix(h ^ uint64_t(k));
    return splitmix_mix(h ^ uint64_t(stream));
}

// Index among n valid actions: floor(u · n) with u the top 53 bits, computed exactly.
inline int64_t counter_index(uint64_t h, uint64_t n) {
    return int64_t((static_cast<unsigned __int128>(h >> 11) * n) >> 53);
}

}  // namespace aope

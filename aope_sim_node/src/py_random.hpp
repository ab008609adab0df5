// CPython's `random` module, bit for bit (AOPE_SPEC.md §20): MT19937 seeded with init_by_array, random() from
// two 32-bit words, and the stateless Kinderman–Monahan normalvariate. The original's noise comes from here.
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

namespace aope {

class PyRandom {
public:
    // random.seed(n) for an int n: the key is |n| in little-endian 32-bit words ([0] for n = 0).
    void seed(int64_t n) {
        uint64_t magnitude = n < 0 ? uint64_t(0) - uint64_t(n) : uint64_t(n);
        std::vector<uint32_t> key;
        while (magnitude != 0) {
            key.push_back(uint32_t(magnitude & 0xffffffffu));
            magnitude >>= 32;
        }
        if (key.empty()) key.push_back(0);
        init_by_array(key.data(), key.size());
    }

    uint32_t next_u32() {
        if (index_ >= kN) twist();
        uint32_t y = state_[index_++];
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c5680u;
        y ^= (y << 15) & 0xefc60000u;
        y ^= y >> 18;
        return y;
    }

    double random() {
        uint32_t a = next_u32() >> 5, b = next_u32() >> 6;
        return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0);
    }

    double normalvariate(double mu, double sigma) {
        static const double kMagic = 4 * std::exp(-0.5) / std::sqrt(2.0);
        double z;
        for (;;) {
            double u1 = random();
            double u2 = 1.0 - random();
            z = kMagic * (u1 - 0.5) / u2;
            double zz = z * z / 4.0;
            if (zz <= -std::log(u2)) break;
        }
        return mu + z * sigma;
    }

private:
    static constexpr int kN = 624;
    static constexpr int kM = 397;

    void init_genrand(uint32_t s) {
        state_[0] = s;
        for (int i = 1; i < kN; ++i)
            state_[i] = 1812433253u * (state_[i - 1] ^ (state_[i - 1] >> 30)) + uint32_t(i);
        index_ = kN;
    }

    void init_by_array(const uint32_t* key, size_t length) {
        init_genrand(19650218u);
        size_t i = 1, j = 0;
        for (size_t k = kN > length ? kN : length; k; --k) {
            state_[i] = (state_[i] ^ ((state_[i - 1] ^ (state_[i - 1] >> 30)) * 1664525u)) + key[j] + uint32_t(j);
            ++i;
            ++j;
            if (i >= kN) {
                state_[0] = state_[kN - 1];
                i = 1;
            }
            if (j >= length) j = 0;
        }
        for (size_t k = kN - 1; k; --k) {
            state_[i] = (state_[i] ^ ((state_[i - 1] ^ (state_[i - 1] >> 30)) * 1566083941u)) - uint32_t(i);
            ++i;
            if (i >= kN) {
                state_[0] = state_[kN - 1];
                i = 1;
            }
        }
        state_[0] = 0x80000000u;
    }

    void twist() {
        static constexpr uint32_t kMatrixA = 0x9908b0dfu, kUpper = 0x80000000u, kLower = 0x7fffffffu;
        for (int i = 0; i < kN; ++i) {
            uint32_t y = (state_[i] & kUpper) | (state_[(i + 1) % kN] & kLower);
            state_[i] = state_[(i + kM) % kN] ^ (y >> 1) ^ ((y & 1u) ? kMatrixA : 0u);
        }
        index_ = 0;
    }

    uint32_t state_[kN] = {};
    int index_ = kN + 1;
};

}  // namespace aope

// run_chain with portable kernels (the build's baseline instruction set): the fallback on CPUs without AVX2+FMA,
// and the path the tests also run (bindings.cpp: kernels="portable").
#include <cmath>
#include <cstdint>

#define AOPE_PPO_ISA portable

namespace aope::ppo::portable {

template <typename T>
void gemm(int64_t M, int64_t N, int64_t R, const T* a, int64_t a_row, int64_t a_red, const T* b, int64_t ldb,
          const T* bias, T* c, int64_t ldc) {
    for (int64_t i = 0; i < M; ++i) {
        T* __restrict row = c + i * ldc;
        for (int64_t j = 0; j < N; ++j) row[j] = bias != nullptr ? bias[j] : T(0);
        for (int64_t r = 0; r < R; ++r) {
            const T x = a[i * a_row + r * a_red];
            const T* __restrict other = b + r * ldb;
            for (int64_t j = 0; j < N; ++j) row[j] += x * other[j];
        }
    }
}

template <typename T>
void tanh_inplace(T* x, int64_t n) {
    for (int64_t i = 0; i < n; ++i) x[i] = std::tanh(x[i]);
}

}  // namespace aope::ppo::portable

#include "chain_impl.hpp"

namespace aope::ppo::portable {
template void run_chain<float>(Network<float>&, const ChainData<float>&, const AdamConfig&);
template void run_chain<double>(Network<double>&, const ChainData<double>&, const AdamConfig&);
template void critic_values<float>(const Network<float>&, const float*, int64_t, float*);
template void critic_values<double>(const Network<double>&, const double*, int64_t, double*);
}  // namespace aope::ppo::portable

// run_chain with AVX2+FMA kernels (compiled with -mavx2 -mfma, CMakeLists.txt; called only where the CPU has them):
// register-blocked GEMM microkernels of 6 rows × 2 vectors (12 accumulators), a masked last vector for widths that
// are not a multiple of the vector, and tanh of 8 floats at a time (double keeps libm's tanh: the float64 path is
// the tests' exact check).
#include <immintrin.h>

#include <algorithm>
#include <cmath>

#define AOPE_PPO_ISA avx2
#define AOPE_INLINE inline __attribute__((always_inline))

namespace aope::ppo::avx2 {
namespace {

template <typename T>
struct Simd;

template <>
struct Simd<float> {
    using Reg = __m256;
    static constexpr int kWidth = 8;
    static AOPE_INLINE Reg zero() { return _mm256_setzero_ps(); }
    static AOPE_INLINE Reg load(const float* p) { return _mm256_loadu_ps(p); }
    static AOPE_INLINE Reg load(const float* p, __m256i mask) { return _mm256_maskload_ps(p, mask); }
    static AOPE_INLINE void store(float* p, Reg v) { _mm256_storeu_ps(p, v); }
    static AOPE_INLINE void store(float* p, __m256i mask, Reg v) { _mm256_maskstore_ps(p, mask, v); }
    static AOPE_INLINE Reg broadcast(const float* p) { return _mm256_broadcast_ss(p); }
    static AOPE_INLINE Reg fma(Reg a, Reg b, Reg c) { return _mm256_fmadd_ps(a, b, c); }
    static AOPE_INLINE __m256i first(int n) {  // lanes 0 … n−1 set
        return _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
    }
};

template <>
struct Simd<double> {
    using Reg = __m256d;
    static constexpr int kWidth = 4;
    static AOPE_INLINE Reg zero() { return _mm256_setzero_pd(); }
    static AOPE_INLINE Reg load(const double* p) { return _mm256_loadu_pd(p); }
    static AOPE_INLINE Reg load(const double* p, __m256i mask) { return _mm256_maskload_pd(p, mask); }
    static AOPE_INLINE void store(double* p, Reg v) { _mm256_storeu_pd(p, v); }
    static AOPE_INLINE void store(double* p, __m256i mask, Reg v) { _mm256_maskstore_pd(p, mask, v); }
    static AOPE_INLINE Reg broadcast(const double* p) { return _mm256_broadcast_sd(p); }
    static AOPE_INLINE Reg fma(Reg a, Reg b, Reg c) { return _mm256_fmadd_pd(a, b, c); }
    static AOPE_INLINE __m256i first(int n) {
        return _mm256_cmpgt_epi64(_mm256_set1_epi64x(n), _mm256_setr_epi64x(0, 1, 2, 3));
    }
};

constexpr int kRows = 6;     // rows of a tile
constexpr int kVectors = 2;  // vectors of a tile's row

template <typename T, bool MASKED>
AOPE_INLINE typename Simd<T>::Reg load(const T* p, __m256i mask) {
    if constexpr (MASKED) return Simd<T>::load(p, mask);
    return Simd<T>::load(p);
}

// C tile [ROWS][VECTORS·width] = bias row (or 0) + A·B over R; with TAIL the last vector is masked. The loops over
// rows and vectors unroll completely, so the accumulators live in registers.
template <typename T, int ROWS, int VECTORS, bool TAIL>
void tile(int64_t R, const T* a, int64_t a_row, int64_t a_red, const T* b, int64_t ldb, const T* bias, T* c,
          int64_t ldc, __m256i mask) {
    using S = Simd<T>;
    using Reg = typename S::Reg;
    constexpr int W = S::kWidth;
    Reg acc[ROWS][VECTORS];
    const Reg first = bias != nullptr ? load<T, TAIL && VECTORS == 1>(bias, mask) : S::zero();
    const Reg second = VECTORS == 2 && bias != nullptr ? load<T, TAIL>(bias + W, mask) : S::zero();
#pragma GCC unroll 8
    for (int i = 0; i < ROWS; ++i) {
        acc[i][0] = first;
        if constexpr (VECTORS == 2) acc[i][VECTORS - 1] = second;
    }
    for (int64_t r = 0; r < R; ++r) {
        const T* row = b + r * ldb;
        const Reg b0 = load<T, TAIL && VECTORS == 1>(row, mask);
        const Reg b1 = VECTORS == 2 ? load<T, TAIL>(row + W, mask) : b0;
        const T* column = a + r * a_red;
#pragma GCC unroll 8
        for (int i = 0; i < ROWS; ++i) {
            const Reg x = S::broadcast(column + i * a_row);
            acc[i][0] = S::fma(x, b0, acc[i][0]);
            if constexpr (VECTORS == 2) acc[i][VECTORS - 1] = S::fma(x, b1, acc[i][VECTORS - 1]);
        }
    }
#pragma GCC unroll 8
    for (int i = 0; i < ROWS; ++i) {
        T* out = c + i * ldc;
        if constexpr (VECTORS == 1) {
            if constexpr (TAIL) S::store(out, mask, acc[i][0]); else S::store(out, acc[i][0]);
        } else {
            S::store(out, acc[i][0]);
            if constexpr (TAIL) S::store(out + W, mask, acc[i][VECTORS - 1]); else S::store(out + W, acc[i][VECTORS - 1]);
        }
    }
}

template <typename T>
using Tile = void (*)(int64_t, const T*, int64_t, int64_t, const T*, int64_t, const T*, T*, int64_t, __m256i);

template <typename T, int ROWS, int VECTORS>
constexpr Tile<T> pick(bool tail) {
    return tail ? &tile<T, ROWS, VECTORS, true> : &tile<T, ROWS, VECTORS, false>;
}

template <typename T, int VECTORS>
Tile<T> pick(int rows, bool tail) {
    switch (rows) {
        case 1: return pick<T, 1, VECTORS>(tail);
        case 2: return pick<T, 2, VECTORS>(tail);
        case 3: return pick<T, 3, VECTORS>(tail);
        case 4: return pick<T, 4, VECTORS>(tail);
        case 5: return pick<T, 5, VECTORS>(tail);
        default: return pick<T, 6, VECTORS>(tail);
    }
}

// e^t for t in [0, 18] (Cephes expf: 2^n · poly(t − n·ln 2)), then tanh = 1 − 2/(e^{2|x|} + 1) above 0.625 and
// Cephes tanhf's odd polynomial below; relative error ~1e-7
AOPE_INLINE __m256 tanh8(__m256 x) {
    const __m256 sign = _mm256_and_ps(x, _mm256_set1_ps(-0.0f));
    const __m256 a = _mm256_xor_ps(x, sign);
    const __m256 z = _mm256_mul_ps(a, a);
    __m256 small = _mm256_set1_ps(-5.70498872745e-3f);
    small = _mm256_fmadd_ps(small, z, _mm256_set1_ps(2.06390887954e-2f));
    small = _mm256_fmadd_ps(small, z, _mm256_set1_ps(-5.37397155531e-2f));
    small = _mm256_fmadd_ps(small, z, _mm256_set1_ps(1.33314422036e-1f));
    small = _mm256_fmadd_ps(small, z, _mm256_set1_ps(-3.33332819422e-1f));
    small = _mm256_fmadd_ps(_mm256_mul_ps(small, z), a, a);
    const __m256 t = _mm256_min_ps(_mm256_add_ps(a, a), _mm256_set1_ps(18.0f));  // tanh(9) is 1 in float32
    const __m256 n = _mm256_floor_ps(_mm256_fmadd_ps(t, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f)));
    __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), t);
    r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
    __m256 poly = _mm256_set1_ps(1.9875691500e-4f);
    poly = _mm256_fmadd_ps(poly, r, _mm256_set1_ps(1.3981999507e-3f));
    poly = _mm256_fmadd_ps(poly, r, _mm256_set1_ps(8.3334519073e-3f));
    poly = _mm256_fmadd_ps(poly, r, _mm256_set1_ps(4.1665795894e-2f));
    poly = _mm256_fmadd_ps(poly, r, _mm256_set1_ps(1.6666665459e-1f));
    poly = _mm256_fmadd_ps(poly, r, _mm256_set1_ps(5.0000001201e-1f));
    poly = _mm256_add_ps(_mm256_fmadd_ps(poly, _mm256_mul_ps(r, r), r), _mm256_set1_ps(1.0f));
    const __m256i exponent = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
    const __m256 e = _mm256_mul_ps(poly, _mm256_castsi256_ps(exponent));
    const __m256 big = _mm256_sub_ps(_mm256_set1_ps(1.0f),
                                     _mm256_div_ps(_mm256_set1_ps(2.0f), _mm256_add_ps(e, _mm256_set1_ps(1.0f))));
    const __m256 value = _mm256_blendv_ps(big, small, _mm256_cmp_ps(a, _mm256_set1_ps(0.625f), _CMP_LT_OQ));
    return _mm256_or_ps(value, sign);
}

}  // namespace

template <typename T>
void gemm(int64_t M, int64_t N, int64_t R, const T* a, int64_t a_row, int64_t a_red, const T* b, int64_t ldb,
          const T* bias, T* c, int64_t ldc) {
    constexpr int W = Simd<T>::kWidth;
    for (int64_t j = 0; j < N; j += kVectors * W) {
        const int columns = int(std::min<int64_t>(kVectors * W, N - j));
        const int vectors = (columns + W - 1) / W;
        const bool tail = columns % W != 0;
        const __m256i mask = Simd<T>::first(columns - (vectors - 1) * W);
        for (int64_t i = 0; i < M; i += kRows) {
            const int rows = int(std::min<int64_t>(kRows, M - i));
            const Tile<T> kernel = vectors == 2 ? pick<T, 2>(rows, tail) : pick<T, 1>(rows, tail);
            kernel(R, a + i * a_row, a_row, a_red, b + j, ldb, bias != nullptr ? bias + j : nullptr, c + i * ldc + j,
                   ldc, mask);
        }
    }
}

template <typename T>
void tanh_inplace(T* x, int64_t n);

template <>
void tanh_inplace<float>(float* x, int64_t n) {
    int64_t i = 0;
    for (; i + 8 <= n; i += 8) _mm256_storeu_ps(x + i, tanh8(_mm256_loadu_ps(x + i)));
    for (; i < n; ++i) x[i] = std::tanh(x[i]);
}

template <>
void tanh_inplace<double>(double* x, int64_t n) {
    for (int64_t i = 0; i < n; ++i) x[i] = std::tanh(x[i]);
}

}  // namespace aope::ppo::avx2

#include "chain_impl.hpp"

namespace aope::ppo::avx2 {
template void run_chain<float>(Network<float>&, const ChainData<float>&, const AdamConfig&);
template void run_chain<double>(Network<double>&, const ChainData<double>&, const AdamConfig&);
template void critic_values<float>(const Network<float>&, const float*, int64_t, float*);
template void critic_values<double>(const Network<double>&, const double*, int64_t, double*);
}  // namespace aope::ppo::avx2

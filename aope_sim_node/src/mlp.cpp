// See mlp.hpp. Compiled with -O3 -ffp-contract=off (CMakeLists.txt): the row-invariance depends on the latter.
#include "mlp.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>

#include "counter_rng.hpp"

#if defined(__x86_64__) && defined(__GNUC__)
// an AVX2 build and a baseline build of the hot loop, picked at load time; both give the same bits
#define AOPE_MLP_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define AOPE_MLP_CLONES
#endif
#define AOPE_INLINE inline __attribute__((always_inline))

namespace aope {
namespace {

constexpr int kPad = 8;
constexpr int kRowTile = 4;

// 8 floats; GCC/Clang vector extensions: each operation is the IEEE operation lane by lane (two SSE operations
// in the baseline build, one AVX operation in the AVX2 build)
typedef float Floats8 __attribute__((vector_size(32)));
typedef int32_t Ints8 __attribute__((vector_size(32)));

AOPE_INLINE Floats8 load8(const float* p) {
    Floats8 v;
    std::memcpy(&v, p, sizeof v);
    return v;
}

AOPE_INLINE Floats8 splat8(float x) { return Floats8{x, x, x, x, x, x, x, x}; }

AOPE_INLINE Floats8 select8(Ints8 condition, Floats8 yes, Floats8 no) {
    // a cast between vector types of one size keeps the bits
    return (Floats8)((condition & (Ints8)yes) | (~condition & (Ints8)no));
}

// Cephes tanhf from +, −, ×, ÷ and bit moves only: an odd polynomial for |x| < 0.625, else 1 − 2/(e^{2|x|} + 1)
// with e^t = 2^n · poly(t − n·ln 2) (Cephes expf); relative error ~1e-7.
AOPE_INLINE Floats8 tanh8(Floats8 x) {
    const Ints8 negative = x < splat8(0.0f);
    const Floats8 a = select8(negative, -x, x);
    const Floats8 z = a * a;
    const Floats8 small =
        ((((splat8(-5.70498872745e-3f) * z + 2.06390887954e-2f) * z - 5.37397155531e-2f) * z + 1.33314422036e-1f) *
             z - 3.33332819422e-1f) * z * a + a;
    const Floats8 t = select8(a < splat8(9.0f), a + a, splat8(18.0f));  // tanh(9) is 1 in float32
    const Ints8 n = __builtin_convertvector(t * 1.44269504088896341f + 0.5f, Ints8);  // t ≥ 0: truncation rounds
    const Floats8 nf = __builtin_convertvector(n, Floats8);
    Floats8 r = t - nf * 0.693359375f;
    r = r - nf * -2.12194440e-4f;
    const Floats8 r2 = r * r;
    const Floats8 poly =
        (((((splat8(1.9875691500e-4f) * r + 1.3981999507e-3f) * r + 8.3334519073e-3f) * r + 4.1665795894e-2f) * r +
          1.6666665459e-1f) * r + 5.0000001201e-1f) * r2 + r + 1.0f;
    const Ints8 bits = (n + 127) << 23;
    const Floats8 e = poly * (Floats8)bits;
    const Floats8 big = 1.0f - 2.0f / (e + 1.0f);
    const Floats8 value = select8(a < splat8(0.625f), small, big);
    return select8(negative, -value, value);
}

// y[r][j0 .. j0 + 8·BLOCKS) for ROWS rows: bias, then + x[r][i] · w[i][j] for i = 0, 1, … in turn, then tanh.
template <int ROWS, int BLOCKS>
AOPE_INLINE void dense_tile(const float* x, int ldx, const MlpLayer& layer, int j0, bool activate, float* y, int ldy) {
    Floats8 acc[ROWS][BLOCKS];
    for (int b = 0; b < BLOCKS; ++b) {
        const Floats8 bias = load8(&layer.bias[size_t(j0 + 8 * b)]);
        for (int r = 0; r < ROWS; ++r) acc[r][b] = bias;
    }
    const float* w = layer.weight_t.data() + j0;
    for (int i = 0; i < layer.in; ++i, w += layer.out_padded) {
        Floats8 wi[BLOCKS];
        for (int b = 0; b < BLOCKS; ++b) wi[b] = load8(w + 8 * b);
        for (int r = 0; r < ROWS; ++r) {
            const float xr = x[r * ldx + i];  // scalar × vector: one broadcast (splat8 builds lane by lane)
            for (int b = 0; b < BLOCKS; ++b) acc[r][b] += xr * wi[b];
        }
    }
    for (int r = 0; r < ROWS; ++r)
        for (int b = 0; b < BLOCKS; ++b) {
            const Floats8 v = activate ? tanh8(acc[r][b]) : acc[r][b];
            std::memcpy(y + r * ldy + j0 + 8 * b, &v, sizeof v);
        }
}

template <int ROWS>
AOPE_INLINE void dense_rows(const float* x, int ldx, const MlpLayer& layer, bool activate, float* y) {
    int j0 = 0;
    for (; j0 + 16 <= layer.out_padded; j0 += 16) dense_tile<ROWS, 2>(x, ldx, layer, j0, activate, y, layer.out_padded);
    for (; j0 < layer.out_padded; j0 += kPad) dense_tile<ROWS, 1>(x, ldx, layer, j0, activate, y, layer.out_padded);
}

AOPE_MLP_CLONES
void dense_layer(const float* x, int64_t rows, const MlpLayer& layer, bool activate, float* y) {
    const int ldx = layer.in;
    int64_t r = 0;
    for (; r + kRowTile <= rows; r += kRowTile)
        dense_rows<kRowTile>(x + r * ldx, ldx, layer, activate, y + r * layer.out_padded);
    for (; r < rows; ++r) dense_rows<1>(x + r * ldx, ldx, layer, activate, y + r * layer.out_padded);
}

}  // namespace

MlpActor::MlpActor(const std::vector<const float*>& weights, const std::vector<const float*>& biases,
                   const std::vector<int>& ins, const std::vector<int>& outs) {
    if (weights.empty() || weights.size() != biases.size() || weights.size() != ins.size() ||
        weights.size() != outs.size())
        throw std::invalid_argument("MlpActor: one weight, bias, input and output size per layer");
    for (size_t l = 0; l < weights.size(); ++l) {
        if (ins[l] < 1 || outs[l] < 1 || (l > 0 && ins[l] != outs[l - 1]))
            throw std::invalid_argument("MlpActor: layer " + std::to_string(l) + " maps " + std::to_string(ins[l]) +
                                        " to " + std::to_string(outs[l]) + " inputs, which does not chain");
        MlpLayer layer;
        layer.in = ins[l];
        layer.out = outs[l];
        layer.out_padded = (outs[l] + kPad - 1) / kPad * kPad;
        layer.weight_t.assign(size_t(layer.in) * layer.out_padded, 0.0f);
        layer.bias.assign(size_t(layer.out_padded), 0.0f);
        for (int o = 0; o < layer.out; ++o) {
            layer.bias[size_t(o)] = biases[l][o];
            for (int i = 0; i < layer.in; ++i)
                layer.weight_t[size_t(i) * layer.out_padded + o] = weights[l][size_t(o) * layer.in + i];
        }
        // the next layer reads the padded width (its extra inputs are zero columns times zero activations)
        layers_.push_back(std::move(layer));
    }
}

void MlpActor::forward(const double* x, int64_t rows, std::vector<float>& out) const {
    std::vector<float> in(size_t(rows) * input_dim());
    for (size_t i = 0; i < in.size(); ++i) in[i] = static_cast<float>(x[i]);
    for (size_t l = 0; l < layers_.size(); ++l) {
        const MlpLayer& layer = layers_[l];
        out.assign(size_t(rows) * layer.out_padded, 0.0f);
        const bool last = l + 1 == layers_.size();
        if (l == 0 || layers_[l - 1].out_padded == layer.in) {
            dense_layer(in.data(), rows, layer, !last, out.data());
        } else {
            // drop the previous layer's padding columns so that rows are `in` wide
            std::vector<float> packed(size_t(rows) * layer.in);
            const int width = layers_[l - 1].out_padded;
            for (int64_t r = 0; r < rows; ++r)
                std::memcpy(&packed[size_t(r) * layer.in], &in[size_t(r) * width], sizeof(float) * layer.in);
            dense_layer(packed.data(), rows, layer, !last, out.data());
        }
        if (!last) in.swap(out);
    }
}

void MlpActor::logits(const double* x, int64_t rows, float* out) const {
    std::vector<float> padded;
    forward(x, rows, padded);
    const MlpLayer& last = layers_.back();
    for (int64_t r = 0; r < rows; ++r)
        std::memcpy(out + r * last.out, &padded[size_t(r) * last.out_padded], sizeof(float) * last.out);
}

void MlpActor::act(const double* x, const int8_t* masks, int64_t rows, const int64_t* seeds, int64_t agent,
                   const int64_t* ks, int64_t stream, bool greedy, int64_t* actions, double* log_probs) const {
    const int n = n_actions();
    for (int64_t r = 0; r < rows; ++r) {
        bool any = false;
        for (int a = 0; a < n; ++a) any = any || masks[r * n + a] != 0;
        if (!any)
            throw std::invalid_argument("no valid action in batch row " + std::to_string(r) + " (k=" +
                                        std::to_string(ks[r]) + "): the mask is all zeros");
    }
    std::vector<float> padded;
    forward(x, rows, padded);
    const int width = layers_.back().out_padded;
    std::vector<double> q(static_cast<size_t>(n));
    for (int64_t r = 0; r < rows; ++r) {
        const float* z = &padded[size_t(r) * width];
        const int8_t* mask = masks + r * n;
        double top = z[0];
        for (int a = 1; a < n; ++a) top = std::max(top, double(z[a]));
        double total = 0.0;
        for (int a = 0; a < n; ++a) {
            q[size_t(a)] = std::exp(double(z[a]) - top);
            total += q[size_t(a)];
        }
        double valid_total = 0.0;
        int last_valid = -1;
        for (int a = 0; a < n; ++a) {
            q[size_t(a)] = mask[a] ? q[size_t(a)] / total : 0.0;
            valid_total += q[size_t(a)];
            if (mask[a]) last_valid = a;
        }
        if (greedy) {
            int best = -1;  // the first of equal maxima
            for (int a = 0; a < n; ++a)
                if (mask[a] && (best < 0 || q[size_t(a)] > q[size_t(best)])) best = a;
            actions[r] = best;
            log_probs[r] = 0.0;
            continue;
        }
        if (!(valid_total > 0.0))
            throw std::invalid_argument("batch row " + std::to_string(r) + " (k=" + std::to_string(ks[r]) +
                                        "): every valid action has probability 0 in float64");
        const double u = double(counter_hash(seeds[r], agent, ks[r], stream) >> 11) * (1.0 / 9007199254740992.0);
        int chosen = last_valid;
        double cumulative = 0.0;
        for (int a = 0; a < n; ++a) {
            if (!mask[a]) continue;
            cumulative += q[size_t(a)] / valid_total;
            if (u < cumulative) { chosen = a; break; }
        }
        actions[r] = chosen;
        log_probs[r] = std::log(q[size_t(chosen)] / valid_total);
    }
}

}  // namespace aope

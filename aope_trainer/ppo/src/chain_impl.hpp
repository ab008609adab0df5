// run_chain for one instruction set: included by chain_avx2.cpp and chain_portable.cpp after each defined
// AOPE_PPO_ISA (its namespace) and, in it, the kernels
//   gemm(M, N, R, A, a_row, a_red, B, ldb, bias, C, ldc): C[i][j] = bias[j] (or 0) + Σ_r A[i·a_row + r·a_red]·B[r·ldb + j]
//   tanh_inplace(x, n)
// Everything else is plain loops that the compiler vectorises for the file's instruction set.
//
// Layouts (activations batch-major [batch][features]): each product reads its right-hand side row by row, so
//   forward  Z = X·Wᵀ + b   reads Wᵀ [in][out]   (layer 1: Wᵀ is the master copy during the chain, its Adam moments
//                                                 too, copied back into the torch layout at the end)
//   backward dX = dZ·W      reads W  [out][in]   (layers 2 and 3: W is the torch tensor, Wᵀ a copy refreshed after
//                                                 each Adam step; layer 1 needs no input gradient)
//   gradient gW = dZᵀ·X     written in the master's layout (layer 1: gWᵀ = Xᵀ·dZ)
// Adam runs on each layer as soon as its gradient is complete (the layer below reads W before it changes), as a
// streaming pass of its own: applied in the gradient product's tiles instead it measured 3 % slower.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "chain.hpp"

namespace aope::ppo::AOPE_PPO_ISA {
namespace {

template <typename T>
void transpose(const T* a, int64_t rows, int64_t cols, T* out) {  // out[c][r] = a[r][c]
    constexpr int64_t kBlock = 16;
    for (int64_t r0 = 0; r0 < rows; r0 += kBlock)
        for (int64_t c0 = 0; c0 < cols; c0 += kBlock)
            for (int64_t r = r0; r < std::min(rows, r0 + kBlock); ++r)
                for (int64_t c = c0; c < std::min(cols, c0 + kBlock); ++c) out[c * rows + r] = a[r * cols + c];
}

// asks for the rows the next step gathers, one request per 64-byte line
template <typename T>
void prefetch_rows(const T* inputs, int64_t in, const int64_t* rows, int64_t n) {
    for (int64_t b = 0; b < n; ++b) {
        const char* row = reinterpret_cast<const char*>(inputs + rows[b] * in);
        for (int64_t byte = 0; byte < in * int64_t(sizeof(T)); byte += 64) __builtin_prefetch(row + byte, 0, 2);
    }
}

// torch.optim.Adam's single-tensor step (torch/optim/adam.py, _single_tensor_adam), no weight decay:
//   m ← m + (1 − β1)(g − m)   (lerp)      v ← β2·v + (1 − β2)·g²
//   p ← p − (lr / (1 − β1ᵗ)) · m / (√v / √(1 − β2ᵗ) + ε)      bias corrections in double, as torch's Python floats
template <typename T>
struct AdamStep {
    T one_minus_beta1, beta2, one_minus_beta2, step_size, bias_correction2_sqrt, eps;

    AdamStep(const AdamConfig& c, int64_t step)
        : one_minus_beta1(T(1.0 - c.beta1)),
          beta2(T(c.beta2)),
          one_minus_beta2(T(1.0 - c.beta2)),
          step_size(T(c.lr / (1.0 - std::pow(c.beta1, double(step))))),
          bias_correction2_sqrt(T(std::sqrt(1.0 - std::pow(c.beta2, double(step))))),
          eps(T(c.eps)) {}

    void operator()(T* __restrict p, const T* __restrict g, T* __restrict m, T* __restrict v, int64_t n) const {
        for (int64_t i = 0; i < n; ++i) {
            m[i] = m[i] + one_minus_beta1 * (g[i] - m[i]);
            v[i] = v[i] * beta2 + one_minus_beta2 * g[i] * g[i];
            p[i] = p[i] - step_size * m[i] / (std::sqrt(v[i]) / bias_correction2_sqrt + eps);
        }
    }
};

template <typename T>
void column_sums(const T* __restrict a, int64_t rows, int64_t cols, T* __restrict out) {
    std::fill(out, out + cols, T(0));
    for (int64_t r = 0; r < rows; ++r)
        for (int64_t c = 0; c < cols; ++c) out[c] += a[r * cols + c];
}

// dZ = dH ⊙ (1 − H²), in place on dH (tanh' from its output)
template <typename T>
void tanh_backward(T* __restrict dh, const T* __restrict h, int64_t n) {
    for (int64_t i = 0; i < n; ++i) dh[i] = dh[i] * (T(1) - h[i] * h[i]);
}

// The critic's loss vf·mean((V − C)²): dL/dV = 2·vf/batch·(V − C).
template <typename T>
void critic_head(const ChainData<T>& d, const int64_t* rows, const T* z3, T* record, T* dz3) {
    const T scale = T(2.0 * d.vf_coef / double(d.batch));
    for (int64_t b = 0; b < d.batch; ++b) {
        record[b] = z3[b];
        dz3[b] = (z3[b] - d.returns[rows[b]]) * scale;
    }
}

// The actor's loss −mean(min(ρA, clip(ρ)A)) − c·mean(H) on the masked, renormalised policy π̂ (log-softmax over the
// valid actions: the same π̂ as softmax, mask and renormalise): dL/dz_j = −(ρA/batch)·[ρA ≤ clip(ρ)A]·(1[j = a] − π_j)
// + (c/batch)·π_j·(log π_j + H) on valid actions, 0 on masked ones.
template <typename T>
void actor_head(const ChainData<T>& d, int64_t out, const int64_t* rows, const T* z3, T* record, T* dz3) {
    const T inverse_batch = T(1.0 / double(d.batch));
    const T low = T(1.0 - d.clip), high = T(1.0 + d.clip), ent_coef = T(d.ent_coef);
    for (int64_t b = 0; b < d.batch; ++b) {
        const T* z = z3 + b * out;
        const T* mask = d.masks + rows[b] * out;
        T* dz = dz3 + b * out;
        T top = -INFINITY;
        for (int64_t j = 0; j < out; ++j) top = std::max(top, mask[j] > 0 ? z[j] : T(-INFINITY));
        T sum = 0;
        for (int64_t j = 0; j < out; ++j) {
            dz[j] = mask[j] > 0 ? std::exp(z[j] - top) : T(0);  // e^(z − top) for now, the gradient below
            sum += dz[j];
        }
        const T log_sum = std::log(sum);
        const int64_t action = d.actions[rows[b]];
        const T ratio = std::exp((z[action] - top - log_sum) - d.old_log_probs[rows[b]]);
        record[b] = ratio;
        const T advantage = d.advantages[rows[b]];
        const T surrogate = ratio * advantage;
        const T clipped = std::min(std::max(ratio, low), high) * advantage;
        const T coefficient = surrogate <= clipped ? -surrogate * inverse_batch : T(0);
        T entropy = 0;
        for (int64_t j = 0; j < out; ++j) {
            dz[j] = dz[j] / sum;  // π
            if (mask[j] > 0) entropy -= dz[j] * (z[j] - top - log_sum);
        }
        const T entropy_scale = ent_coef * inverse_batch;
        for (int64_t j = 0; j < out; ++j) {
            const T pi = dz[j];
            dz[j] = (T(j == action) - pi) * coefficient;
            if (ent_coef != T(0) && mask[j] > 0) dz[j] += entropy_scale * pi * ((z[j] - top - log_sum) + entropy);
        }
    }
}

// The backward pass and Adam step of layer 2 or 3 (W [out][h] on tanh outputs H [batch][h] below): the input
// gradient dZ_below = (dZ·W) ⊙ (1 − H²) with W before its step, then gW = dZᵀ·H, gb = Σ dZ, Adam, and Wᵀ refreshed
template <typename T>
void upper_backward(LayerTensors<T>& l, int64_t out, int64_t h, int64_t batch, const T* dz, const T* below,
                    T* dz_below, T* grad, T* grad_bias, T* wt, const AdamStep<T>& step) {
    gemm<T>(batch, h, out, dz, out, 1, l.weight, h, nullptr, dz_below, h);
    tanh_backward(dz_below, below, batch * h);
    gemm<T>(out, h, batch, dz, 1, out, below, h, nullptr, grad, h);
    column_sums(dz, batch, out, grad_bias);
    step(l.weight, grad, l.weight_exp_avg, l.weight_exp_avg_sq, out * h);
    step(l.bias, grad_bias, l.bias_exp_avg, l.bias_exp_avg_sq, out);
    transpose(l.weight, out, h, wt);
}

}  // namespace

template <typename T>
void run_chain(Network<T>& net, const ChainData<T>& d, const AdamConfig& adam) {
    const int64_t in = net.in, h = net.hidden, out = net.out, batch = d.batch;
    LayerTensors<T>& l1 = net.layers[0];
    LayerTensors<T>& l2 = net.layers[1];
    LayerTensors<T>& l3 = net.layers[2];
    // layer 1's master copies, transposed; layers 2 and 3 transposed weights for the forward pass
    std::vector<T> w1t(in * h), m1t(in * h), v1t(in * h), w2t(h * h), w3t(h * out);
    transpose(l1.weight, h, in, w1t.data());
    transpose(l1.weight_exp_avg, h, in, m1t.data());
    transpose(l1.weight_exp_avg_sq, h, in, v1t.data());
    transpose(l2.weight, h, h, w2t.data());
    transpose(l3.weight, out, h, w3t.data());
    std::vector<T> x(batch * in), h1(batch * h), h2(batch * h), z3(batch * out), dz3(batch * out), dz2(batch * h),
        dz1(batch * h), grad(std::max(in, h) * h), grad_bias(h);
    for (int64_t s = 0; s < d.steps; ++s) {
        const int64_t* rows = d.plan + s * batch;
        for (int64_t b = 0; b < batch; ++b) std::copy_n(d.inputs + rows[b] * in, in, x.data() + b * in);
        if (s + 1 < d.steps) prefetch_rows(d.inputs, in, rows + batch, batch);  // random rows: hide their misses
        // forward
        gemm<T>(batch, h, in, x.data(), in, 1, w1t.data(), h, l1.bias, h1.data(), h);
        tanh_inplace<T>(h1.data(), batch * h);
        gemm<T>(batch, h, h, h1.data(), h, 1, w2t.data(), h, l2.bias, h2.data(), h);
        tanh_inplace<T>(h2.data(), batch * h);
        gemm<T>(batch, out, h, h2.data(), h, 1, w3t.data(), out, l3.bias, z3.data(), out);
        T* record = d.record + s * batch;
        if (d.returns != nullptr)
            critic_head(d, rows, z3.data(), record, dz3.data());
        else
            actor_head(d, out, rows, z3.data(), record, dz3.data());
        const AdamStep<T> step(adam, net.adam_steps + s + 1);
        upper_backward(l3, out, h, batch, dz3.data(), h2.data(), dz2.data(), grad.data(), grad_bias.data(),
                       w3t.data(), step);
        upper_backward(l2, h, h, batch, dz2.data(), h1.data(), dz1.data(), grad.data(), grad_bias.data(), w2t.data(),
                       step);
        // layer 1, in the transposed layout: gWᵀ = Xᵀ·dZ
        gemm<T>(in, h, batch, x.data(), 1, in, dz1.data(), h, nullptr, grad.data(), h);
        column_sums(dz1.data(), batch, h, grad_bias.data());
        step(w1t.data(), grad.data(), m1t.data(), v1t.data(), in * h);
        step(l1.bias, grad_bias.data(), l1.bias_exp_avg, l1.bias_exp_avg_sq, h);
    }
    transpose(w1t.data(), in, h, l1.weight);
    transpose(m1t.data(), in, h, l1.weight_exp_avg);
    transpose(v1t.data(), in, h, l1.weight_exp_avg_sq);
}

template <typename T>
void critic_values(const Network<T>& net, const T* inputs, int64_t rows, T* values) {
    const int64_t in = net.in, h = net.hidden;
    const LayerTensors<T>* l = net.layers;
    std::vector<T> w1t(in * h), w2t(h * h);
    transpose(l[0].weight, h, in, w1t.data());
    transpose(l[1].weight, h, h, w2t.data());
    constexpr int64_t kBlock = 192;  // rows at a time: the activations stay in L2
    std::vector<T> h1(kBlock * h), h2(kBlock * h);
    for (int64_t r0 = 0; r0 < rows; r0 += kBlock) {
        const int64_t n = std::min(kBlock, rows - r0);
        gemm<T>(n, h, in, inputs + r0 * in, in, 1, w1t.data(), h, l[0].bias, h1.data(), h);
        tanh_inplace<T>(h1.data(), n * h);
        gemm<T>(n, h, h, h1.data(), h, 1, w2t.data(), h, l[1].bias, h2.data(), h);
        tanh_inplace<T>(h2.data(), n * h);
        gemm<T>(n, 1, h, h2.data(), h, 1, l[2].weight, 1, l[2].bias, values + r0, 1);
    }
}

}  // namespace aope::ppo::AOPE_PPO_ISA

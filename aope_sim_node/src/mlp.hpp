// The §16.1 actor (Linear → tanh → Linear → tanh → Linear) with the §16.2 masked, renormalised distribution, for
// acting (aope_agents/learned/mlp.py). float32 network like the PyTorch one; the result of every row depends on
// that row alone, bit for bit: each output is its bias plus x[i]·w[i] added one i after another (compiled with
// -ffp-contract=off, so no fused multiply-add), vectorised across outputs and rows but never across i, and tanh
// is built from basic IEEE operations (no libm call). So any batch size, thread count or SIMD width gives the
// same bits. No BLAS.
#pragma once

#include <cstdint>
#include <vector>

namespace aope {

// One Linear layer, its weight transposed to [in][out_padded] (out padded with zero columns to a multiple of 8).
struct MlpLayer {
    int in = 0;
    int out = 0;
    int out_padded = 0;
    std::vector<float> weight_t;
    std::vector<float> bias;  // out_padded entries, zero beyond out
};

class MlpActor {
public:
    // weights in PyTorch's layout: weight [out][in] row-major, bias [out]; layers in order (the last: the logits)
    MlpActor(const std::vector<const float*>& weights, const std::vector<const float*>& biases,
             const std::vector<int>& ins, const std::vector<int>& outs);

    int input_dim() const { return layers_.front().in; }
    int n_actions() const { return layers_.back().out; }

    // logits [rows][n_actions] of the actor inputs x [rows][input_dim] (rounded to float32 first, as torch's .float())
    void logits(const double* x, int64_t rows, float* out) const;

    // Per row: p = softmax(logits), q = p ⊙ mask, π̂ = q / Σq (in double). Sampling: u = the top 53 bits of
    // counter_hash(seeds[r], agent, ks[r], stream) / 2^53, the first action a in index order with u < Σ_{b≤a} π̂_b
    // (the last valid action if rounding leaves u above the total), log_prob = log π̂(a). Greedy: the first argmax
    // of q, log_prob 0. Throws std::invalid_argument naming the row when a mask has no valid action.
    void act(const double* x, const int8_t* masks, int64_t rows, const int64_t* seeds, int64_t agent, const int64_t* ks,
             int64_t stream, bool greedy, int64_t* actions, double* log_probs) const;

private:
    // the padded logits [rows][out_padded of the last layer] (row-major) into `out`
    void forward(const double* x, int64_t rows, std::vector<float>& out) const;

    std::vector<MlpLayer> layers_;
};

}  // namespace aope

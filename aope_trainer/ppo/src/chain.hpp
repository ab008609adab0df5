// One network's whole PPO update chain (every minibatch step of aope_trainer/ppo/update.py's plan) in one call:
// gather, forward, backward and torch.optim.Adam per step, with no per-operation dispatch. The network is the §16.1
// MLP in → hidden → hidden → out (tanh), each with its own shapes (no padding between networks). The parameters and
// Adam moments are the torch tensors' memory (PyTorch layout: weight [out][in] row-major), updated in place.
//
// Built twice (chain_impl.hpp): an AVX2+FMA build (register-blocked GEMM microkernels, vector tanh) and a portable
// build (plain loops, libm tanh), each in a namespace of its own so that no inline function is shared between the
// two instruction sets; bindings.cpp picks one at run time.
#pragma once

#include <cstdint>

namespace aope::ppo {

// one Linear layer's tensors: weight [out][in], bias [out], with Adam's exp_avg and exp_avg_sq of each
template <typename T>
struct LayerTensors {
    T* weight;
    T* bias;
    T* weight_exp_avg;
    T* bias_exp_avg;
    T* weight_exp_avg_sq;
    T* bias_exp_avg_sq;
};

template <typename T>
struct Network {
    int64_t in, hidden, out;
    LayerTensors<T> layers[3];
    int64_t adam_steps;  // steps Adam took before this chain (torch's state["step"])
};

struct AdamConfig {
    double lr, beta1, beta2, eps;
};

// The chain's data: rows of the network's transitions and the plan's [steps][batch] row indices. A critic has
// `returns`; an actor has masks (1 = valid), actions, old log-probabilities and advantages.
template <typename T>
struct ChainData {
    const T* inputs;  // [rows][in]
    int64_t rows;
    const int64_t* plan;  // [steps][batch], each in [0, rows)
    int64_t steps, batch;
    const T* returns;  // critic: [rows]
    double vf_coef;
    const T* masks;  // actor: [rows][out]
    const int64_t* actions;
    const T* old_log_probs;
    const T* advantages;
    double clip, ent_coef;
    T* record;  // [steps][batch]: the critic's V or the actor's ratio ρ of each step, before its update
};

// V of every row of inputs [rows][in] into values [rows] (a critic's forward pass alone): each row's value depends on
// that row only, so any split of the rows gives the same bits
#define AOPE_PPO_ENTRY_POINTS                                                              \
    template <typename T>                                                                 \
    void run_chain(Network<T>& net, const ChainData<T>& data, const AdamConfig& adam);    \
    template <typename T>                                                                 \
    void critic_values(const Network<T>& net, const T* inputs, int64_t rows, T* values);

namespace avx2 {
AOPE_PPO_ENTRY_POINTS
}
namespace portable {
AOPE_PPO_ENTRY_POINTS
}

}  // namespace aope::ppo

// Python bindings of the compiled PPO update (_ppo, used by aope_trainer/ppo/update.py): critic_chain and
// actor_chain run one network's whole chain of minibatch steps (chain.hpp) in place on numpy views of its torch
// tensors, critic_values a critic's forward pass alone, all with the GIL released (two calls run on two threads). Every array is checked first (shape, dtype,
// C order, writability, index ranges): a mismatch raises ValueError naming the array, before anything changes.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <array>
#include <cstdint>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "chain.hpp"

namespace py = pybind11;
using aope::ppo::AdamConfig;
using aope::ppo::ChainData;
using aope::ppo::Network;

namespace {

const char* const kTensorNames[6] = {"layer 1 weight", "layer 1 bias", "layer 2 weight",
                                     "layer 2 bias",   "layer 3 weight", "layer 3 bias"};

std::string shape_of(const py::array& a) {
    std::ostringstream out;
    out << "(";
    for (py::ssize_t i = 0; i < a.ndim(); ++i) out << (i ? ", " : "") << a.shape(i);
    out << (a.ndim() == 1 ? ",)" : ")");
    return out.str();
}

std::string shape_of(const std::vector<int64_t>& shape) {
    std::ostringstream out;
    out << "(";
    for (size_t i = 0; i < shape.size(); ++i) out << (i ? ", " : "") << shape[i];
    out << (shape.size() == 1 ? ",)" : ")");
    return out.str();
}

// The checks of one call; `fail` raises ValueError("<function>: <array> <what>").
struct Checker {
    std::string function;

    [[noreturn]] void fail(const std::string& name, const std::string& what) const {
        throw py::value_error(function + ": " + name + " " + what);
    }

    void check(const py::array& a, const std::string& name, const py::dtype& dtype, const std::vector<int64_t>& shape,
               bool writable) const {
        if (!a.dtype().is(dtype))
            fail(name, "has dtype " + std::string(py::str(a.dtype())) + ", expected " + std::string(py::str(dtype)));
        bool same = a.ndim() == py::ssize_t(shape.size());
        for (size_t i = 0; same && i < shape.size(); ++i) same = a.shape(i) == shape[i];
        if (!same) fail(name, "has shape " + shape_of(a) + ", expected " + shape_of(shape));
        if (!(a.flags() & py::array::c_style)) fail(name, "is not C-contiguous");
        if (writable && !a.writeable()) fail(name, "is read-only (it is updated in place)");
    }

    void check_indices(const int64_t* values, int64_t n, int64_t limit, const std::string& name) const {
        for (int64_t i = 0; i < n; ++i)
            if (values[i] < 0 || values[i] >= limit)
                fail(name, "holds " + std::to_string(values[i]) + " at flat index " + std::to_string(i) +
                               ", outside [0, " + std::to_string(limit) + ")");
    }
};

template <typename T>
T* data_of(py::array& a) {  // params of a forward pass alone may be read-only: nothing writes through them then
    return static_cast<T*>(a.writeable() ? a.mutable_data() : const_cast<void*>(a.data()));
}

// The network's six tensors (PyTorch order: weight, bias per layer), checked against the shapes of params[0]
// (hidden × in) and params[4] (out × hidden), and their Adam moments (none for a forward pass alone).
template <typename T>
Network<T> network(const Checker& c, std::vector<py::array>& params, std::vector<py::array>* exp_avgs,
                   std::vector<py::array>* exp_avg_sqs, int64_t adam_steps) {
    const bool moments = exp_avgs != nullptr;
    for (auto* list : {&params, exp_avgs, exp_avg_sqs})
        if (list != nullptr && list->size() != 6)
            c.fail(list == &params ? "params" : list == exp_avgs ? "exp_avgs" : "exp_avg_sqs",
                   "has " + std::to_string(list->size()) + " arrays, expected 6 (weight and bias of 3 layers)");
    if (params[0].ndim() != 2 || params[4].ndim() != 2)
        c.fail("params[0] and params[4]", "must be 2-d weights, got shapes " + shape_of(params[0]) + " and " +
                                              shape_of(params[4]));
    const int64_t hidden = params[0].shape(0), in = params[0].shape(1), out = params[4].shape(0);
    const std::vector<int64_t> shapes[6] = {{hidden, in}, {hidden}, {hidden, hidden}, {hidden}, {out, hidden}, {out}};
    const py::dtype dtype = py::dtype::of<T>();
    for (int k = 0; k < 6; ++k) {
        const std::string which = std::string("[") + std::to_string(k) + "] (" + kTensorNames[k] + ")";
        c.check(params[size_t(k)], "params" + which, dtype, shapes[k], moments);
        if (!moments) continue;
        c.check((*exp_avgs)[size_t(k)], "exp_avgs" + which, dtype, shapes[k], true);
        c.check((*exp_avg_sqs)[size_t(k)], "exp_avg_sqs" + which, dtype, shapes[k], true);
    }
    if (adam_steps < 0) c.fail("adam_steps", "is " + std::to_string(adam_steps) + ", expected >= 0");
    Network<T> net{in, hidden, out, {}, adam_steps};
    for (int layer = 0; layer < 3; ++layer) {
        const size_t w = size_t(2 * layer), b = w + 1;
        net.layers[layer] = {data_of<T>(params[w]), data_of<T>(params[b]), nullptr, nullptr, nullptr, nullptr};
        if (moments)
            net.layers[layer] = {data_of<T>(params[w]),      data_of<T>(params[b]),      data_of<T>((*exp_avgs)[w]),
                                 data_of<T>((*exp_avgs)[b]), data_of<T>((*exp_avg_sqs)[w]), data_of<T>((*exp_avg_sqs)[b])};
    }
    return net;
}

// inputs [rows][in], plan [steps][batch] of row indices, record [steps][batch]
template <typename T>
ChainData<T> chain_data(const Checker& c, const Network<T>& net, py::array& inputs, py::array& plan,
                        py::array& record) {
    const py::dtype dtype = py::dtype::of<T>();
    if (inputs.ndim() != 2) c.fail("inputs", "has shape " + shape_of(inputs) + ", expected (rows, " +
                                                 std::to_string(net.in) + ")");
    const int64_t rows = inputs.shape(0);
    c.check(inputs, "inputs", dtype, {rows, net.in}, false);
    if (plan.ndim() != 2) c.fail("plan", "has shape " + shape_of(plan) + ", expected (steps, batch)");
    const int64_t steps = plan.shape(0), batch = plan.shape(1);
    c.check(plan, "plan", py::dtype::of<int64_t>(), {steps, batch}, false);
    c.check(record, "record", dtype, {steps, batch}, true);
    const auto* indices = static_cast<const int64_t*>(plan.data());
    c.check_indices(indices, steps * batch, rows, "plan");
    ChainData<T> d{};
    d.inputs = static_cast<const T*>(inputs.data());
    d.rows = rows;
    d.plan = indices;
    d.steps = steps;
    d.batch = batch;
    d.record = data_of<T>(record);
    return d;
}

AdamConfig adam_config(double lr, double beta1, double beta2, double eps) { return {lr, beta1, beta2, eps}; }

bool has_avx2() {
#if defined(__x86_64__) && defined(__GNUC__)
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
    return false;
#endif
}

// "auto": avx2 where the CPU has AVX2 and FMA, else portable
bool use_avx2(const Checker& c, const std::string& kernels) {
    if (kernels == "portable") return false;
    if (kernels == "avx2") {
        if (!has_avx2()) c.fail("kernels", "'avx2' asked for, but this CPU lacks AVX2 or FMA");
        return true;
    }
    if (kernels != "auto") c.fail("kernels", "is '" + kernels + "', expected 'auto', 'avx2' or 'portable'");
    return has_avx2();
}

template <typename T>
void run(Network<T>& net, const ChainData<T>& d, const AdamConfig& adam, bool avx2) {
    py::gil_scoped_release release;
    if (avx2)
        aope::ppo::avx2::run_chain<T>(net, d, adam);
    else
        aope::ppo::portable::run_chain<T>(net, d, adam);
}

// float32 or float64, after params[0]'s dtype
template <typename Call>
void by_dtype(const Checker& c, const py::array& first, Call call) {
    if (first.dtype().is(py::dtype::of<float>()))
        call(float{});
    else if (first.dtype().is(py::dtype::of<double>()))
        call(double{});
    else
        c.fail("params[0]", "has dtype " + std::string(py::str(first.dtype())) + ", expected float32 or float64");
}

void critic_chain(std::vector<py::array> params, std::vector<py::array> exp_avgs, std::vector<py::array> exp_avg_sqs,
                  int64_t adam_steps, double lr, double beta1, double beta2, double eps, py::array inputs,
                  py::array plan, py::array returns, double vf_coef, py::array record, const std::string& kernels) {
    const Checker c{"critic_chain"};
    if (params.empty()) c.fail("params", "is empty, expected 6 arrays");
    by_dtype(c, params[0], [&](auto zero) {
        using T = decltype(zero);
        Network<T> net = network<T>(c, params, &exp_avgs, &exp_avg_sqs, adam_steps);
        if (net.out != 1) c.fail("params[4] (layer 3 weight)", "has " + std::to_string(net.out) +
                                                                   " rows, a critic has 1 output");
        ChainData<T> d = chain_data<T>(c, net, inputs, plan, record);
        c.check(returns, "returns", py::dtype::of<T>(), {d.rows}, false);
        d.returns = static_cast<const T*>(returns.data());
        d.vf_coef = vf_coef;
        const bool avx2 = use_avx2(c, kernels);
        run<T>(net, d, adam_config(lr, beta1, beta2, eps), avx2);
    });
}

void actor_chain(std::vector<py::array> params, std::vector<py::array> exp_avgs, std::vector<py::array> exp_avg_sqs,
                 int64_t adam_steps, double lr, double beta1, double beta2, double eps, py::array inputs,
                 py::array plan, py::array masks, py::array actions, py::array old_log_probs, py::array advantages,
                 double clip, double ent_coef, py::array record, const std::string& kernels) {
    const Checker c{"actor_chain"};
    if (params.empty()) c.fail("params", "is empty, expected 6 arrays");
    by_dtype(c, params[0], [&](auto zero) {
        using T = decltype(zero);
        Network<T> net = network<T>(c, params, &exp_avgs, &exp_avg_sqs, adam_steps);
        ChainData<T> d = chain_data<T>(c, net, inputs, plan, record);
        c.check(masks, "masks", py::dtype::of<T>(), {d.rows, net.out}, false);
        c.check(actions, "actions", py::dtype::of<int64_t>(), {d.rows}, false);
        c.check(old_log_probs, "old_log_probs", py::dtype::of<T>(), {d.rows}, false);
        c.check(advantages, "advantages", py::dtype::of<T>(), {d.rows}, false);
        d.actions = static_cast<const int64_t*>(actions.data());
        c.check_indices(d.actions, d.rows, net.out, "actions");
        d.masks = static_cast<const T*>(masks.data());
        d.old_log_probs = static_cast<const T*>(old_log_probs.data());
        d.advantages = static_cast<const T*>(advantages.data());
        d.clip = clip;
        d.ent_coef = ent_coef;
        const bool avx2 = use_avx2(c, kernels);
        run<T>(net, d, adam_config(lr, beta1, beta2, eps), avx2);
    });
}

void critic_values(std::vector<py::array> params, py::array inputs, py::array values, const std::string& kernels) {
    const Checker c{"critic_values"};
    if (params.empty()) c.fail("params", "is empty, expected 6 arrays");
    by_dtype(c, params[0], [&](auto zero) {
        using T = decltype(zero);
        const Network<T> net = network<T>(c, params, nullptr, nullptr, 0);
        if (net.out != 1) c.fail("params[4] (layer 3 weight)", "has " + std::to_string(net.out) +
                                                                   " rows, a critic has 1 output");
        if (inputs.ndim() != 2) c.fail("inputs", "has shape " + shape_of(inputs) + ", expected (rows, " +
                                                     std::to_string(net.in) + ")");
        const int64_t rows = inputs.shape(0);
        c.check(inputs, "inputs", py::dtype::of<T>(), {rows, net.in}, false);
        c.check(values, "values", py::dtype::of<T>(), {rows}, true);
        const bool avx2 = use_avx2(c, kernels);
        const auto* x = static_cast<const T*>(inputs.data());
        T* out = data_of<T>(values);
        py::gil_scoped_release release;
        if (avx2)
            aope::ppo::avx2::critic_values<T>(net, x, rows, out);
        else
            aope::ppo::portable::critic_values<T>(net, x, rows, out);
    });
}

}  // namespace

PYBIND11_MODULE(_ppo, m) {
    m.doc() = "The compiled PPO update chains of aope_trainer.ppo.update (GIL released while a chain runs).";
    m.def("critic_chain", &critic_chain, py::arg("params"), py::arg("exp_avgs"), py::arg("exp_avg_sqs"),
          py::arg("adam_steps"), py::arg("lr"), py::arg("beta1"), py::arg("beta2"), py::arg("eps"), py::arg("inputs"),
          py::arg("plan"), py::arg("returns"), py::arg("vf_coef"), py::arg("record"), py::arg("kernels") = "auto",
          "Every step of a critic's plan (forward, loss vf·MSE(V, C), backward, Adam) in place on its tensors and "
          "Adam moments; record[s] gets V of step s's minibatch before the step.");
    m.def("actor_chain", &actor_chain, py::arg("params"), py::arg("exp_avgs"), py::arg("exp_avg_sqs"),
          py::arg("adam_steps"), py::arg("lr"), py::arg("beta1"), py::arg("beta2"), py::arg("eps"), py::arg("inputs"),
          py::arg("plan"), py::arg("masks"), py::arg("actions"), py::arg("old_log_probs"), py::arg("advantages"),
          py::arg("clip"), py::arg("ent_coef"), py::arg("record"), py::arg("kernels") = "auto",
          "Every step of an actor's plan (forward, clipped surrogate − ent_coef·entropy of the masked policy, "
          "backward, Adam) in place on its tensors and Adam moments; record[s] gets the ratios ρ of step s.");
    m.def("critic_values", &critic_values, py::arg("params"), py::arg("inputs"), py::arg("values"),
          py::arg("kernels") = "auto",
          "A critic's forward pass alone: values[r] = V(inputs[r]) (each row on its own: any split of the rows gives "
          "the same bits).");
    m.def("best_kernels", [] { return std::string(has_avx2() ? "avx2" : "portable"); },
          "The kernels 'auto' picks on this CPU: 'avx2' (AVX2 and FMA) or 'portable'.");
}

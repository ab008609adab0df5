// Python bindings of the compiled AOPE core (_core): Sim (the Backend protocol of aope_sim_node/sim/contract.py),
// VecSim (N episodes in lockstep, filling numpy arrays in place), the built-in policies (run_episodes, the counter
// generator, the noise draws), the recorder's DecisionStamper and MCAP record fillers, and MlpActor (the learned
// actors' batch-invariant forward pass).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <cstring>
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

#include "counter_rng.hpp"
#include "mlp.hpp"
#include "policies.hpp"
#include "py_random.hpp"
#include "records.hpp"
#include "sim.hpp"
#include "stamper.hpp"

#define STRINGIFY(x) #x
#define MACRO_STRINGIFY(x) STRINGIFY(x)

namespace py = pybind11;
using aope::Sim;

namespace {

using Int64Array = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;
using Int8Array = py::array_t<int8_t, py::array::c_style | py::array::forcecast>;

// The pending request exists only between reset() and the episode's end.
void require_pending(const Sim& sim, const char* what) {
    if (!sim.is_reset()) throw std::runtime_error(std::string("Sim.") + what + "() called before reset()");
    if (sim.done()) throw std::runtime_error(std::string("Sim.") + what + "() called after the episode's end");
    if (!sim.has_pending())
        throw std::runtime_error(std::string("Sim.") + what + "(): no decision is pending (decide() took it, or "
                                 "run_until() stopped between ticks)");
}

template <typename Fill>
py::array_t<double> vector_payload(size_t size, Fill fill) {
    py::array_t<double> out(size);
    fill(out.mutable_data());
    return out;
}

py::dict robot_dict(const aope::Robot& robot) {
    py::dict d;
    py::list flags;
    for (int i = 0; i < robot.flags.size; ++i) flags.append(aope::kFlagNames[robot.flags.items[i]]);
    d["started"] = robot.started;
    d["pos"] = robot.pos;
    d["dir"] = robot.dir;
    d["flags"] = flags;
    d["w_move"] = robot.w_move;
    d["w_rot"] = robot.w_rot;
    d["w_pick"] = robot.w_pick;
    d["w_place"] = robot.w_place;
    return d;
}

py::dict snapshot(const Sim& sim) {
    if (!sim.is_reset()) throw std::runtime_error("Sim.snapshot() called before reset()");
    py::dict d;
    d["t"] = sim.tick();
    d["phase"] = sim.phase();
    py::list conveyors;
    for (const aope::Conveyor& c : sim.conveyors()) {
        py::list items;
        for (int i = 0; i < c.size(); ++i) items.append(py::make_tuple(c.xs[i], c.types[i]).cast<py::list>());
        py::dict cd;
        cd["items"] = items;
        cd["loading_type"] = c.loading_type;
        cd["put_countdown"] = c.put_countdown;
        cd["lock_x"] = c.lock_x;
        cd["n_loading"] = c.loading_type == aope::kNone ? 0 : sim.batch_remaining(c.loading_type);
        cd["n_picked"] = c.picked;
        conveyors.append(cd);
    }
    d["conveyors"] = conveyors;
    d["carousel"] = py::cast(std::vector<int>(sim.carousel().begin(), sim.carousel().end()));
    py::list boxes;
    for (int b = 0; b < sim.n_boxes(); ++b) {
        const aope::Box& box = sim.boxes()[b];
        py::list unsorted;
        for (const auto& [type, count] : box.unsorted) unsorted.append(py::make_tuple(type, count).cast<py::list>());
        py::dict bd;
        bd["ship"] = box.ship;
        bd["unsorted"] = unsorted;
        bd["completed"] = box.completed;
        bd["swap_timer"] = box.swap_timer;
        boxes.append(bd);
    }
    d["boxes"] = boxes;
    py::dict pr1 = robot_dict(sim.pr1());
    pr1["scheduled"] = sim.pr1().scheduled;
    py::list held;
    if (sim.pr1().held != aope::kNone) held.append(sim.pr1().held);
    pr1["held"] = held;
    d["pr1"] = pr1;
    py::dict pr2 = robot_dict(sim.pr2());
    pr2["target"] = sim.pr2().target;
    pr2["held"] = sim.pr2().held;
    d["pr2"] = pr2;
    d["n_backlog"] = sim.n_backlog();
    d["n_loading"] = sim.n_loading();
    d["n_conv"] = sim.n_conv();
    d["n_rot"] = sim.n_rot();
    d["n_sorted"] = sim.n_sorted();
    d["n_alloc"] = sim.n_alloc();
    return d;
}

py::list events_to_python(const std::vector<aope::Event>& events) {
    py::list out;
    for (const aope::Event& e : events)
        out.append(py::make_tuple(e.tick, aope::kProcessNames[e.process], int(e.index), aope::kStatusNames[e.status],
                                  aope::kReasonNames[e.reason]));
    return out;
}

aope::Orders make_orders(const std::vector<std::vector<int>>& ship_types,
                         const std::vector<std::vector<int>>& ship_counts, const std::vector<int>& type_locations) {
    return aope::Orders(ship_types, ship_counts, type_locations);
}

// N episodes in lockstep; every request field lives in a numpy array owned here and filled in place.
class VecSim {
public:
    VecSim(const aope::Orders& orders, int64_t n_envs) : orders_(orders) {
        if (n_envs < 1) throw std::invalid_argument("VecSim: n_envs must be >= 1, got " + std::to_string(n_envs));
        for (int64_t i = 0; i < n_envs; ++i) envs_.emplace_back(orders_);
        a_max_ = 0;
        d_max_ = 0;
        for (int a = 0; a < 4; ++a) {
            a_max_ = std::max(a_max_, orders_.n_actions(a));
            d_max_ = std::max(d_max_, orders_.actor_dim(a));
        }
        const py::ssize_t n = n_envs;
        seeds_ = py::array_t<int64_t>(n);
        agent_ = py::array_t<int64_t>(n);
        k_ = py::array_t<int64_t>(n);
        frame_ = py::array_t<int64_t>(n);
        conveyor_ = py::array_t<int64_t>(n);
        done_ = py::array_t<bool>(n);
        t_end_ = py::array_t<int64_t>(n);
        decisions_ = py::array_t<int64_t>({n, py::ssize_t(4)});
        masks_ = py::array_t<int8_t>({n, py::ssize_t(a_max_)});
        actor_inputs_ = py::array_t<double>({n, py::ssize_t(d_max_)});
        global_states_ = py::array_t<double>({n, py::ssize_t(orders_.global_dim())});
        rule_features_ = py::array_t<double>({n, py::ssize_t(a_max_), py::ssize_t(4)});
        for (py::array* array : std::initializer_list<py::array*>{&seeds_, &agent_, &k_, &frame_, &conveyor_, &done_,
                                                                  &t_end_, &decisions_, &masks_, &actor_inputs_,
                                                                  &global_states_, &rule_features_})
            std::memset(array->mutable_data(), 0, array->nbytes());
        // raw pointers, so that publish() touches no Python object while the GIL is released
        out_ = {seeds_.mutable_data(), agent_.mutable_data(),  k_.mutable_data(),     frame_.mutable_data(),
                conveyor_.mutable_data(), t_end_.mutable_data(), decisions_.mutable_data(), done_.mutable_data(),
                masks_.mutable_data()};
        for (int64_t* field : {out_.agent, out_.k, out_.frame, out_.conveyor, out_.t_end})
            std::fill(field, field + n, -1);
        std::fill(out_.done, out_.done + n, true);
    }

    int64_t size() const { return int64_t(envs_.size()); }

    void reset(const Int64Array& seeds) {
        check_length(seeds, "seeds");
        const int64_t* s = seeds.data();
        {
            py::gil_scoped_release release;
            for (size_t i = 0; i < envs_.size(); ++i) {
                envs_[i].reset(s[i]);
                out_.seeds[i] = s[i];
                publish(i);
            }
        }
    }

    void step(const Int64Array& actions) {
        check_length(actions, "actions");
        if (all_done())
            throw std::runtime_error("VecSim.step(): every episode has ended (or none was reset): call reset(seeds)");
        const int64_t* a = actions.data();
        for (size_t i = 0; i < envs_.size(); ++i) {
            const Sim& sim = envs_[i];
            if (sim.done()) continue;
            if (!sim.is_valid(a[i])) {
                std::ostringstream msg;
                msg << "episode " << i << " (seed " << sim.seed() << "): invalid action " << a[i] << " for "
                    << aope::kProcessNames[sim.agent()] << " at k=" << sim.k() << ", tick " << sim.tick()
                    << " (frame " << sim.frame() << "): " << sim.invalid_reason(a[i]) << "; no episode was stepped";
                throw std::invalid_argument(msg.str());
            }
        }
        py::gil_scoped_release release;
        for (size_t i = 0; i < envs_.size(); ++i) {
            if (envs_[i].done()) continue;
            envs_[i].step(int(a[i]));
            publish(i);
        }
    }

    py::array_t<double> fill_actor_inputs() {
        return fill_rows(actor_inputs_, d_max_, [](const Sim& sim, double* row) { sim.actor_input(row); });
    }

    py::array_t<double> fill_global_states() {
        return fill_rows(global_states_, orders_.global_dim(),
                         [](const Sim& sim, double* row) { sim.global_state(row); });
    }

    py::array_t<double> fill_rule_features() {
        return fill_rows(rule_features_, a_max_ * 4, [](const Sim& sim, double* row) { sim.rule_features(row, 4); });
    }

    const aope::Orders& orders() const { return orders_; }
    int a_max() const { return a_max_; }
    int d_max() const { return d_max_; }
    bool all_done() const {
        for (const Sim& sim : envs_)
            if (sim.is_reset() && !sim.done()) return false;
        return true;
    }
    const Sim& env(int64_t i) const {
        if (i < 0 || i >= size()) throw std::out_of_range("VecSim.snapshot: episode index " + std::to_string(i) +
                                                          " outside 0.." + std::to_string(size() - 1));
        return envs_[size_t(i)];
    }

    py::array_t<int64_t> seeds_, agent_, k_, frame_, conveyor_, t_end_, decisions_;
    py::array_t<bool> done_;
    py::array_t<int8_t> masks_;
    py::array_t<double> actor_inputs_, global_states_, rule_features_;

private:
    bool live(size_t i) const { return envs_[i].is_reset() && !envs_[i].done(); }

    // The fill_* loop: each episode's row of `array` ([N, width]) zeroed, then written by write(sim, row) while the
    // episode is live (a template, so the writer is inlined as in a hand-written loop).
    template <class WriteRow>
    py::array_t<double> fill_rows(py::array_t<double>& array, int width, WriteRow write) {
        double* row = array.mutable_data();
        for (size_t i = 0; i < envs_.size(); ++i, row += width) {
            std::fill(row, row + width, 0.0);
            if (live(i)) write(envs_[i], row);
        }
        return array;
    }

    void check_length(const Int64Array& array, const char* name) const {
        if (array.ndim() != 1 || array.shape(0) != size()) {
            std::ostringstream msg;
            msg << "VecSim: " << name << " must be a 1-d int64 array of length " << size() << ", got shape (";
            for (py::ssize_t d = 0; d < array.ndim(); ++d) msg << (d ? ", " : "") << array.shape(d);
            msg << ")";
            throw std::invalid_argument(msg.str());
        }
    }

    // Copies the request fields of episode i into the arrays (called without the GIL: raw buffers only).
    void publish(size_t i) {
        const Sim& sim = envs_[i];
        const bool done = sim.done();
        out_.agent[i] = done ? -1 : sim.agent();
        out_.k[i] = done ? -1 : sim.k();
        out_.frame[i] = done ? -1 : sim.frame();
        out_.conveyor[i] = done ? aope::kNone : sim.conveyor();
        out_.done[i] = done;
        out_.t_end[i] = sim.t_end();
        for (int a = 0; a < 4; ++a) out_.decisions[i * 4 + a] = sim.decision_counts()[a];
        int8_t* mask = out_.masks + i * a_max_;
        std::fill(mask, mask + a_max_, 0);
        if (!done) std::copy(sim.mask().begin(), sim.mask().end(), mask);
    }

    struct Buffers {
        int64_t *seeds, *agent, *k, *frame, *conveyor, *t_end, *decisions;
        bool* done;
        int8_t* masks;
    };

    const aope::Orders orders_;
    std::vector<Sim> envs_;
    int a_max_, d_max_;
    Buffers out_{};
};

// fill_float64_payloads: checks the arguments (with the GIL), then builds the payloads without it.
py::object fill_float64_payloads(py::array out, const py::bytes& payload_template, const py::list& fields,
                                 const Int64Array& rows) {
    if (out.dtype().kind() != 'u' || out.itemsize() != 1 || out.ndim() != 2 || out.strides(1) != 1)
        throw std::invalid_argument("fill_float64_payloads: out must be a [m, payload_bytes] uint8 array with "
                                    "contiguous rows");
    if (!out.writeable()) throw std::invalid_argument("fill_float64_payloads: out is read-only");
    const std::string template_bytes = payload_template;
    const size_t payload_bytes = template_bytes.size();
    const int64_t m = rows.size();
    if (size_t(out.shape(1)) != payload_bytes || out.shape(0) != m)
        throw std::invalid_argument("fill_float64_payloads: out is [" + std::to_string(out.shape(0)) + ", " +
                                    std::to_string(out.shape(1)) + "], the rows and template need [" +
                                    std::to_string(m) + ", " + std::to_string(payload_bytes) + "]");
    const auto [lowest, highest] = std::minmax_element(rows.data(), rows.data() + m);
    using Float64Rows = py::array_t<double, py::array::c_style | py::array::forcecast>;
    std::vector<Float64Rows> keep_alive;
    std::vector<aope::Float64Field> parsed;
    std::vector<std::pair<size_t, size_t>> spans;
    for (const py::handle& item : fields) {
        auto [offset, values_object] = item.cast<std::pair<int64_t, py::object>>();
        Float64Rows values = Float64Rows::ensure(values_object);
        if (!values || values.ndim() != 2)
            throw std::invalid_argument("fill_float64_payloads: each field is (payload_offset, float64 [n, width])");
        const size_t width = values.shape(1);
        if (offset < 0 || size_t(offset) + 8 * width > payload_bytes)
            throw std::invalid_argument("fill_float64_payloads: a field of " + std::to_string(width) +
                                        " doubles at byte " + std::to_string(offset) + " leaves the " +
                                        std::to_string(payload_bytes) + "-byte payload");
        if (m > 0 && (*lowest < 0 || *highest >= values.shape(0)))
            throw std::invalid_argument("fill_float64_payloads: rows " + std::to_string(*lowest) + ".." +
                                        std::to_string(*highest) + " outside a field of " +
                                        std::to_string(values.shape(0)) + " rows");
        parsed.push_back({size_t(offset), width, values.data()});
        spans.emplace_back(size_t(offset), size_t(offset) + 8 * width);
        keep_alive.push_back(std::move(values));
    }
    std::sort(spans.begin(), spans.end());
    for (size_t f = 1; f < spans.size(); ++f)
        if (spans[f].first < spans[f - 1].second)
            throw std::invalid_argument("fill_float64_payloads: fields overlap at byte " +
                                        std::to_string(spans[f].first));
    aope::NonFiniteValue found;
    {
        py::gil_scoped_release release;
        found = aope::fill_float64_payloads(static_cast<uint8_t*>(out.mutable_data()), out.strides(0),
                                            reinterpret_cast<const uint8_t*>(template_bytes.data()), payload_bytes,
                                            parsed, rows.data(), m);
    }
    if (found.message < 0) return py::none();
    return py::make_tuple(found.message, found.payload_offset);
}

using UInt64Array = py::array_t<uint64_t, py::array::c_style | py::array::forcecast>;

void fill_message_headers(py::array out, int channel_id, int64_t first_sequence, const UInt64Array& log_times,
                          const UInt64Array& publish_times) {
    if (out.dtype().kind() != 'u' || out.itemsize() != 1 || out.ndim() != 2 || out.strides(1) != 1 ||
        out.shape(1) < 31)
        throw std::invalid_argument("fill_message_headers: out must be an [m, record_bytes >= 31] uint8 array with "
                                    "contiguous rows");
    if (!out.writeable()) throw std::invalid_argument("fill_message_headers: out is read-only");
    const int64_t m = out.shape(0);
    if (log_times.size() != m || publish_times.size() != m)
        throw std::invalid_argument("fill_message_headers: " + std::to_string(m) + " records need as many log and "
                                    "publish times, got " + std::to_string(log_times.size()) + " and " +
                                    std::to_string(publish_times.size()));
    if (channel_id < 0 || channel_id > 0xFFFF || first_sequence < 0 || first_sequence + m > (int64_t(1) << 32))
        throw std::invalid_argument("fill_message_headers: channel id or sequence out of the uint16/uint32 range");
    auto* records = static_cast<uint8_t*>(out.mutable_data());
    const ptrdiff_t row_stride = out.strides(0);
    const size_t record_bytes = size_t(out.shape(1));
    py::gil_scoped_release release;
    aope::fill_message_headers(records, row_stride, record_bytes, uint16_t(channel_id), uint32_t(first_sequence),
                               log_times.data(), publish_times.data(), m);
}


// DecisionStamper(columns=...): {kind: {field: column}} for kinds 0 (request), 1 (action) and 2 (applied).
std::array<aope::DecisionColumns, 3> decision_columns(const py::dict& columns) {
    std::array<aope::DecisionColumns, 3> result;
    for (int kind = 0; kind < 3; ++kind) {
        if (!columns.contains(py::int_(kind)))
            throw std::invalid_argument("DecisionStamper: no columns of kind " + std::to_string(kind));
        const py::dict of_kind = columns[py::int_(kind)].cast<py::dict>();
        aope::DecisionColumns& out = result[size_t(kind)];
        std::vector<std::pair<const char*, size_t*>> fields = {
            {"wire_version", &out.wire_version}, {"run", &out.run}, {"episode", &out.episode}, {"seed", &out.seed},
            {"k", &out.k}};
        if (kind != int(aope::DecisionKind::action))
            fields.insert(fields.end(), {{"agent", &out.agent}, {"frame", &out.frame}});
        for (auto [name, column] : fields) {
            if (!of_kind.contains(name))
                throw std::invalid_argument("DecisionStamper: kind " + std::to_string(kind) + " has no column of " +
                                            name);
            *column = of_kind[name].cast<size_t>();
        }
    }
    return result;
}

// DecisionStamper.stamp: the messages' uids and ticks, and their payloads as one uint8 block per message size.
py::tuple stamp_messages(aope::DecisionStamper& stamper, const py::list& messages, bool unknown_ok) {
    const size_t n = messages.size();
    std::vector<const uint8_t*> data(n);
    std::vector<size_t> sizes(n);
    std::vector<size_t> block_of(n);
    std::vector<size_t> block_sizes, block_counts;
    std::unordered_map<size_t, size_t> block_by_size;
    for (size_t i = 0; i < n; ++i) {
        PyObject* item = PyList_GET_ITEM(messages.ptr(), Py_ssize_t(i));
        char* buffer;
        Py_ssize_t length;
        if (!PyBytes_Check(item) || PyBytes_AsStringAndSize(item, &buffer, &length) != 0)
            throw std::invalid_argument("DecisionStamper.stamp: message " + std::to_string(i) + " is not bytes");
        data[i] = reinterpret_cast<const uint8_t*>(buffer);
        sizes[i] = size_t(length);
        const auto [found, added] = block_by_size.try_emplace(sizes[i], block_sizes.size());
        if (added) {
            block_sizes.push_back(sizes[i]);
            block_counts.push_back(0);
        }
        block_of[i] = found->second;
        ++block_counts[found->second];
    }
    std::vector<const aope::DecisionLayout*> layouts(n);
    std::vector<int64_t> unknown;
    {
        py::gil_scoped_release release;  // the bytes objects stay alive: `messages` holds them
        for (size_t i = 0; i < n; ++i)
            if (!(layouts[i] = stamper.match(data[i], sizes[i]))) unknown.push_back(int64_t(i));
    }
    if (!unknown.empty() && !unknown_ok)  // nothing stamped: the caller registers layouts and calls again
        return py::make_tuple(py::none(), py::array_t<int64_t>(unknown.size(), unknown.data()), py::none(),
                              py::none());
    py::array_t<int64_t> ticks(n);
    std::vector<py::array_t<uint8_t>> payloads;
    std::vector<py::array_t<int64_t>> rows;
    for (size_t b = 0; b < block_sizes.size(); ++b) {
        payloads.emplace_back(std::vector<py::ssize_t>{py::ssize_t(block_counts[b]), py::ssize_t(block_sizes[b])});
        rows.emplace_back(py::ssize_t(block_counts[b]));
    }
    std::vector<uint8_t*> payload_data;
    std::vector<int64_t*> row_data;
    for (size_t b = 0; b < block_sizes.size(); ++b) {
        payload_data.push_back(payloads[b].mutable_data());
        row_data.push_back(rows[b].mutable_data());
    }
    int64_t* tick_data = ticks.mutable_data();
    std::vector<int64_t> python_rows;
    std::vector<std::array<int64_t, 4>> runs;  // run, episode, seed, messages: consecutive stamped ones of a uid
    {
        py::gil_scoped_release release;
        std::vector<size_t> filled(block_sizes.size(), 0);
        for (size_t i = 0; i < n; ++i) {
            int64_t uid[3];
            tick_data[i] = -1;
            if (!layouts[i] || !stamper.stamp(*layouts[i], data[i], uid, tick_data + i)) {
                python_rows.push_back(int64_t(i));
            } else if (!runs.empty() && runs.back()[0] == uid[0] && runs.back()[1] == uid[1] &&
                       runs.back()[2] == uid[2]) {
                ++runs.back()[3];
            } else {
                runs.push_back({uid[0], uid[1], uid[2], 1});
            }
            const size_t b = block_of[i];
            std::memcpy(payload_data[b] + filled[b] * block_sizes[b], data[i], sizes[i]);
            row_data[b][filled[b]++] = int64_t(i);
        }
    }
    py::list blocks, uid_runs;
    for (size_t b = 0; b < block_sizes.size(); ++b) blocks.append(py::make_tuple(payloads[b], rows[b]));
    for (const auto& run : runs) uid_runs.append(py::make_tuple(py::make_tuple(run[0], run[1], run[2]), run[3]));
    return py::make_tuple(ticks, py::array_t<int64_t>(python_rows.size(), python_rows.data()), blocks, uid_runs);
}

using Float32Array = py::array_t<float, py::array::c_style | py::array::forcecast>;
using Float64Array = py::array_t<double, py::array::c_style | py::array::forcecast>;

// An MlpActor from [(weight float32 [out, in], bias float32 [out]), ...] in PyTorch's layout.
aope::MlpActor make_mlp_actor(const std::vector<std::pair<Float32Array, Float32Array>>& layers) {
    std::vector<const float*> weights, biases;
    std::vector<int> ins, outs;
    for (size_t l = 0; l < layers.size(); ++l) {
        const auto& [weight, bias] = layers[l];
        if (weight.ndim() != 2 || bias.ndim() != 1 || bias.shape(0) != weight.shape(0))
            throw std::invalid_argument("MlpActor: layer " + std::to_string(l) + " needs weight [out, in] and bias [out]");
        weights.push_back(weight.data());
        biases.push_back(bias.data());
        ins.push_back(int(weight.shape(1)));
        outs.push_back(int(weight.shape(0)));
    }
    return aope::MlpActor(weights, biases, ins, outs);
}

// The rows of a [rows, width] array argument, with an error naming it when its shape is not that.
py::ssize_t checked_rows(const py::array& array, const char* name, py::ssize_t width) {
    if (array.ndim() != 2 || array.shape(1) != width)
        throw std::invalid_argument(std::string("MlpActor: ") + name + " must have shape [rows, " +
                                    std::to_string(width) + "]");
    return array.shape(0);
}
}  // namespace

PYBIND11_MODULE(_core, m) {
    m.doc() = R"doc(AOPE compiled core: the tick-exact simulator of AOPE_SPEC.md (§1–§14, §17, §20) in C++.

Sim implements the Backend protocol of aope_sim_node/sim/contract.py; VecSim steps N episodes in lockstep and fills
numpy arrays in place; run_episodes plays built-in policies entirely in C++.

GIL policy: Sim's methods hold the GIL (each call is short). VecSim.reset/step and run_episodes release it
while they simulate; run_episodes can also spread episodes over n_threads C++ threads.
fill_message_headers and fill_float64_payloads (the bag writer's record builders) release it while they copy.
Errors: invalid actions and bad arguments raise ValueError, call-order errors and the t_max cap RuntimeError.)doc";
    m.attr("__version__") = MACRO_STRINGIFY(AOPE_VERSION_INFO);
    m.attr("TICK_CAP") = aope::kTickCap;

    py::class_<Sim>(m, "Sim", "One episode at a time in the agent-iteration shape (the Backend protocol).")
        .def(py::init([](const std::vector<std::vector<int>>& ship_types,
                         const std::vector<std::vector<int>>& ship_counts, const std::vector<int>& type_locations) {
                 return std::make_unique<Sim>(make_orders(ship_types, ship_counts, type_locations));
             }),
             py::arg("ship_types"), py::arg("ship_counts"), py::arg("type_locations"),
             "Order lines per shipment (type indices, piece counts) and the storage location 0..5 of each type.")
        .def("reset", &Sim::reset, py::arg("seed"), "Re-seed the noise and run to the first decision (FR, frame 0).")
        .def_property_readonly("done", &Sim::done)
        .def_property_readonly("k", &Sim::k, "Index of the pending decision in the joint sequence.")
        .def_property_readonly("agent", &Sim::agent)
        .def_property_readonly("conveyor", &Sim::conveyor, "Deciding conveyor for PC, -1 otherwise.")
        .def_property_readonly("frame", &Sim::frame, "Decision tick (0..3 for the reset decisions).")
        .def_property_readonly("tick", &Sim::tick, "Physical tick t (0 during the reset decisions; T_end at the end).")
        .def_property_readonly("t_end", &Sim::t_end, "T_end in ticks once done, else -1.")
        .def_property_readonly("seed", &Sim::seed)
        .def_property_readonly("decision_counts",
                               [](const Sim& s) {
                                   auto c = s.decision_counts();
                                   return py::make_tuple(c[0], c[1], c[2], c[3]);
                               })
        .def_property_readonly("n_ship", [](const Sim& s) { return s.orders().n_ship; })
        .def_property_readonly("n_type", [](const Sim& s) { return s.orders().n_type; })
        .def("n_actions", [](const Sim& s, int agent) { return s.orders().n_actions(agent); }, py::arg("agent"))
        .def("actor_dim", [](const Sim& s, int agent) { return s.orders().actor_dim(agent); }, py::arg("agent"))
        .def_property_readonly("global_dim", [](const Sim& s) { return s.orders().global_dim(); })
        .def(
            "mask",
            [](const Sim& s) {
                require_pending(s, "mask");
                py::array_t<int8_t> out(s.mask().size());
                std::copy(s.mask().begin(), s.mask().end(), out.mutable_data());
                return out;
            },
            "int8 0/1 mask of the pending request (a fresh copy).")
        .def(
            "observation",
            [](const Sim& s) {
                require_pending(s, "observation");
                return vector_payload(aope::kObsDims[s.agent()], [&](double* o) { s.observation(o); });
            },
            "Observation of the pending request (§14.1–14.4).")
        .def(
            "actor_input",
            [](const Sim& s) {
                require_pending(s, "actor_input");
                return vector_payload(s.orders().actor_dim(s.agent()), [&](double* o) { s.actor_input(o); });
            },
            "observation ++ mask ++ [frame / 5e4].")
        .def(
            "global_state",
            [](const Sim& s) {
                require_pending(s, "global_state");
                return vector_payload(s.orders().global_dim(), [&](double* o) { s.global_state(o); });
            },
            "Critic global state of §14.5 at the pending decision.")
        .def(
            "rule_features",
            [](const Sim& s) {
                require_pending(s, "rule_features");
                const int cols = aope::kRuleFeatureDims[s.agent()];
                py::array_t<double> out({py::ssize_t(s.n_actions()), py::ssize_t(cols)});
                std::fill(out.mutable_data(), out.mutable_data() + out.size(), 0.0);
                s.rule_features(out.mutable_data(), cols);
                return out;
            },
            "§17 true-state features, one row per action, rows of invalid actions 0 (layout in api.py).")
        .def(
            "builtin_action",
            [](const Sim& s, const std::string& spec) {
                require_pending(s, "builtin_action");
                std::vector<double> scratch;
                return aope::choose_action(aope::parse_agent_policy(spec, s.agent()), s, scratch);
            },
            py::arg("spec"),
            "The action the built-in policy `spec` (the deciding agent's: first-valid, last-valid, random:N or its "
            "rule) takes for the pending request, as run_episodes plays it. ValueError for an unknown spec.")
        .def("step", &Sim::step, py::arg("action"),
             "Apply the action to the pending request; True at the episode's end. ValueError for an invalid "
             "action (state unchanged), RuntimeError before reset / after the end / at the t_max cap.")
        .def("run_until", &Sim::run_until, py::arg("last_tick"),
             "Defer the pending decision (its unit waits, status waiting/'controller') and run ticks until tick "
             "last_tick has run or another agent's decision is pending; True at the episode's end. RuntimeError "
             "for a reset decision.")
        .def("decide", &Sim::decide, py::arg("agent"), py::arg("action"),
             "Apply the agent's pending or deferred decision now, without running on. ValueError for an invalid "
             "action (state unchanged), RuntimeError when the agent owes no decision.")
        .def_property_readonly("has_pending", &Sim::has_pending,
                               "A decision is pending (False after decide() or a run_until() that stopped at a tick).")
        .def(
            "deferred",
            [](const Sim& s) {
                py::dict out;
                for (int a = 0; a < 4; ++a) {
                    const aope::DeferredDecision& d = s.deferred(a);
                    if (d.waiting) out[py::int_(a)] = py::make_tuple(d.k, d.frame);
                }
                return out;
            },
            "The deferred decisions: agent -> (k, frame).")
        .def_property("skip_idle_ticks", &Sim::skip_idle_ticks, &Sim::set_skip_idle_ticks,
                      "Skip idle stretches in closed form (default True; never while events are recorded).")
        .def("snapshot", &snapshot, "The whole state as a dict (see _core.pyi).")
        .def("set_event_recording", &Sim::set_event_recording, py::arg("on"),
             "Record status-change events at every tick end (the last status of each unit is kept until reset).")
        .def(
            "drain_events", [](Sim& s) { return events_to_python(s.drain_events()); },
            "The recorded (tick, process, index, status, reason) tuples since the last drain (reset clears them).");

    py::class_<VecSim>(m, "VecSim", "N episodes in lockstep; request fields are numpy arrays filled in place.")
        .def(py::init([](const std::vector<std::vector<int>>& ship_types,
                         const std::vector<std::vector<int>>& ship_counts, const std::vector<int>& type_locations,
                         int64_t n_envs) {
                 return std::make_unique<VecSim>(make_orders(ship_types, ship_counts, type_locations), n_envs);
             }),
             py::arg("ship_types"), py::arg("ship_counts"), py::arg("type_locations"), py::arg("n_envs"))
        .def("__len__", &VecSim::size)
        .def_property_readonly("n_envs", &VecSim::size)
        .def_property_readonly("a_max", &VecSim::a_max)
        .def_property_readonly("d_max", &VecSim::d_max)
        .def_property_readonly("global_dim", [](const VecSim& v) { return v.orders().global_dim(); })
        .def("n_actions", [](const VecSim& v, int agent) { return v.orders().n_actions(agent); }, py::arg("agent"))
        .def("actor_dim", [](const VecSim& v, int agent) { return v.orders().actor_dim(agent); }, py::arg("agent"))
        .def_property_readonly("all_done", &VecSim::all_done)
        .def("reset", &VecSim::reset, py::arg("seeds"), "Reset episode i with seeds[i] (int64 [N]).")
        .def("step", &VecSim::step, py::arg("actions"),
             "Apply actions[i] to every episode not done (entries of done episodes are ignored). All actions are "
             "checked first: ValueError naming the episode, nothing stepped.")
        .def("fill_actor_inputs", &VecSim::fill_actor_inputs, "Fill and return actor_inputs [N, d_max].")
        .def("fill_global_states", &VecSim::fill_global_states, "Fill and return global_states [N, global_dim].")
        .def("fill_rule_features", &VecSim::fill_rule_features, "Fill and return rule_features [N, a_max, 4].")
        .def("snapshot", [](const VecSim& v, int64_t i) { return snapshot(v.env(i)); }, py::arg("index"))
        .def_readonly("seeds", &VecSim::seeds_)
        .def_readonly("agent", &VecSim::agent_)
        .def_readonly("k", &VecSim::k_)
        .def_readonly("frame", &VecSim::frame_)
        .def_readonly("conveyor", &VecSim::conveyor_)
        .def_readonly("done", &VecSim::done_)
        .def_readonly("t_end", &VecSim::t_end_)
        .def_readonly("decisions", &VecSim::decisions_)
        .def_readonly("masks", &VecSim::masks_)
        .def_readonly("actor_inputs", &VecSim::actor_inputs_)
        .def_readonly("global_states", &VecSim::global_states_)
        .def_readonly("rule_features", &VecSim::rule_features_);

    m.def(
        "run_episodes",
        [](const std::vector<std::vector<int>>& ship_types, const std::vector<std::vector<int>>& ship_counts,
           const std::vector<int>& type_locations, const Int64Array& seeds, const py::object& policy,
           int n_threads, bool skip_idle_ticks) {
            aope::Orders orders = make_orders(ship_types, ship_counts, type_locations);
            aope::PolicySet policies;
            if (py::isinstance<py::str>(policy)) {
                policies = aope::parse_policy_set(policy.cast<std::string>());
            } else {
                auto specs = policy.cast<std::vector<std::string>>();
                if (specs.size() != 4)
                    throw std::invalid_argument("run_episodes: the policy list must name 4 agents (FR, PC, PR1, PR2),"
                                                " got " + std::to_string(specs.size()));
                for (int a = 0; a < 4; ++a) policies[a] = aope::parse_agent_policy(specs[a], a);
            }
            const int64_t n = seeds.size();
            std::vector<aope::EpisodeResult> results(n);
            {
                py::gil_scoped_release release;
                aope::run_episodes(orders, seeds.data(), n, policies, n_threads, skip_idle_ticks, results.data());
            }
            py::array_t<int64_t> t_end(n);
            py::array_t<int64_t> decisions({py::ssize_t(n), py::ssize_t(4)});
            for (int64_t i = 0; i < n; ++i) {
                t_end.mutable_data()[i] = results[i].t_end;
                for (int a = 0; a < 4; ++a) decisions.mutable_data()[i * 4 + a] = results[i].decisions[a];
            }
            return py::make_tuple(t_end, decisions);
        },
        py::arg("ship_types"), py::arg("ship_counts"), py::arg("type_locations"), py::arg("seeds"),
        py::arg("policy"), py::arg("n_threads") = 1, py::arg("skip_idle_ticks") = true,
        "Play one episode per seed with a built-in policy; returns (t_end int64 [N], decisions int64 [N, 4]).");


    py::class_<aope::DecisionStamper>(
        m, "DecisionStamper",
        "The recorder's per-message work on requests, answers and applied decisions (GIL released): match each "
        "message against the registered layouts, read its uid and stamp it with its decision's sim tick "
        "(aope_sim_node.recording.stamps.decision_ticks; an answer takes its pending request's tick).")
        .def(py::init([](int64_t reset_agent, int64_t reset_decisions, double wire_version, const py::dict& columns) {
                 return aope::DecisionStamper(reset_agent, reset_decisions, wire_version, decision_columns(columns));
             }),
             py::arg("reset_agent"), py::arg("reset_decisions"), py::arg("wire_version"), py::arg("columns"),
             "columns: {kind: {field: column}}, where each field read lies in the float64 data of the messages of "
             "kind 0 (request), 1 (action) and 2 (applied): wire_version, run, episode, seed, k, and agent and frame "
             "but for answers.")
        .def(
            "add_layout",
            [](aope::DecisionStamper& stamper, size_t message_bytes, const py::bytes& prefix, const py::bytes& mask,
               int kind) {
                if (kind < 0 || kind > 2)
                    throw std::invalid_argument("DecisionStamper.add_layout: kind must be 0 (request), 1 (action) "
                                                "or 2 (applied), got " + std::to_string(kind));
                const std::string prefix_bytes = prefix, mask_bytes = mask;
                stamper.add_layout(message_bytes, std::vector<uint8_t>(prefix_bytes.begin(), prefix_bytes.end()),
                                   std::vector<uint8_t>(mask_bytes.begin(), mask_bytes.end()),
                                   static_cast<aope::DecisionKind>(kind));
            },
            py::arg("message_bytes"), py::arg("prefix"), py::arg("mask"), py::arg("kind"),
            "Register a validated layout of kind 0 request, 1 action, 2 applied: its CDR prefix (the bytes before "
            "the data) and the mask of its significant bytes; the fields' offsets follow from the columns.")
        .def("clear_layouts", &aope::DecisionStamper::clear_layouts, "Forget every registered layout.")
        .def("stamp", &stamp_messages, py::arg("messages"), py::arg("unknown_ok"),
             "Stamp a list of CDR messages (bytes). Returns (ticks int64 [n], python_rows, blocks, uid_runs): "
             "ticks -1 where a message is not stamped, python_rows the messages left to the caller (no registered "
             "layout, another wire version, fields that are not integers), blocks one (payloads uint8 [c, size], "
             "rows) per message size in order of appearance, uid_runs ((run, episode, seed), count) per run of "
             "consecutive stamped messages of one episode. When a message matches no layout and unknown_ok is "
             "false, nothing is stamped: (None, unknown_rows, None, None).")
        .def_property_readonly("pending_requests", &aope::DecisionStamper::pending_requests)
        .def_property_readonly_static("APPLIED_GENERATION", [](py::object) {
            return aope::DecisionStamper::kAppliedGeneration;
        }, "how many applied decisions a generation of the recently applied ones holds (two are kept)");
    m.def("fill_float64_payloads", &fill_float64_payloads, py::arg("out"), py::arg("payload_template"),
          py::arg("fields"), py::arg("rows"),
          "Write m CDR payloads of float64-array messages into out [m, payload_bytes] (GIL released): the template "
          "bytes, and per field (payload_offset, float64 [n, width]) the values of row rows[i]. Returns None, or "
          "(message, payload_offset) of the first non-finite value (payloads before it are written).");
    m.def("fill_message_headers", &fill_message_headers, py::arg("out"), py::arg("channel_id"),
          py::arg("first_sequence"), py::arg("log_times"), py::arg("publish_times"),
          "Write the 31-byte MCAP Message header at the start of each row of out [m, record_bytes] (GIL released): "
          "opcode 5, record length, channel id, sequence first_sequence + i, log and publish time i.");
    m.def(
        "check_builtin_policy",
        [](const std::string& spec, int agent) {
            if (agent < 0 || agent > 3) throw std::invalid_argument("agent must be 0..3, got " + std::to_string(agent));
            aope::parse_agent_policy(spec, agent);
        },
        py::arg("spec"), py::arg("agent"),
        "Raise ValueError unless `spec` is a built-in policy of the agent (first-valid, last-valid, random:N, its "
        "rule), as run_episodes and Sim.builtin_action take it.");
    m.def(
        "counter_hash",
        [](int64_t seed, int64_t agent, int64_t k, int64_t stream) {
            return aope::counter_hash(seed, agent, k, stream);
        },
        py::arg("seed"), py::arg("agent"), py::arg("k"), py::arg("stream") = 0,
        "aope_sim_node.sim.counter_rng.counter_hash, as the built-in random policy computes it.");
    m.def(
        "counter_choose",
        [](const Int8Array& mask, int64_t seed, int64_t agent, int64_t k, int64_t stream) {
            std::vector<int> valid;
            for (py::ssize_t a = 0; a < mask.size(); ++a)
                if (mask.data()[a]) valid.push_back(int(a));
            if (valid.empty()) throw std::invalid_argument("counter_choose: the mask is all zeros");
            return valid[size_t(aope::counter_index(aope::counter_hash(seed, agent, k, stream), valid.size()))];
        },
        py::arg("mask"), py::arg("seed"), py::arg("agent"), py::arg("k"), py::arg("stream") = 0,
        "The action the built-in random:stream policy takes for this mask and key.");

    py::class_<aope::MlpActor>(
        m, "MlpActor",
        "The §16.1 actor in float32 with the §16.2 masked distribution (aope_agents.learned.mlp); every row's "
        "result depends on that row alone, bit for bit (see mlp.hpp). GIL released while it computes.")
        .def(py::init(&make_mlp_actor), py::arg("layers"),
             "layers: [(weight float32 [out, in], bias float32 [out]), ...] in order, tanh between them.")
        .def_property_readonly("input_dim", &aope::MlpActor::input_dim)
        .def_property_readonly("n_actions", &aope::MlpActor::n_actions)
        .def(
            "logits",
            [](const aope::MlpActor& actor, const Float64Array& x) {
                const py::ssize_t rows = checked_rows(x, "x", actor.input_dim());
                py::array_t<float> out({rows, py::ssize_t(actor.n_actions())});
                const double* in = x.data();
                float* data = out.mutable_data();
                {
                    py::gil_scoped_release release;
                    actor.logits(in, rows, data);
                }
                return out;
            },
            py::arg("x"), "Logits float32 [rows, n_actions] of the actor inputs x [rows, input_dim].")
        .def(
            "act",
            [](const aope::MlpActor& actor, const Float64Array& x, const Int8Array& masks, const Int64Array& seeds,
               int64_t agent, const Int64Array& ks, int64_t stream, bool greedy) {
                const py::ssize_t rows = checked_rows(x, "x", actor.input_dim());
                if (checked_rows(masks, "masks", actor.n_actions()) != rows || seeds.ndim() != 1 ||
                    seeds.shape(0) != rows || ks.ndim() != 1 || ks.shape(0) != rows)
                    throw std::invalid_argument("MlpActor.act: x, masks, seeds and ks must have the same rows");
                py::array_t<int64_t> actions(rows);
                py::array_t<double> log_probs(rows);
                const double* in = x.data();
                const int8_t* mask = masks.data();
                const int64_t* seed = seeds.data();
                const int64_t* k = ks.data();
                int64_t* action = actions.mutable_data();
                double* log_prob = log_probs.mutable_data();
                {
                    py::gil_scoped_release release;
                    actor.act(in, mask, rows, seed, agent, k, stream, greedy, action, log_prob);
                }
                return py::make_tuple(actions, log_probs);
            },
            py::arg("x"), py::arg("masks"), py::arg("seeds"), py::arg("agent"), py::arg("ks"), py::arg("stream"),
            py::arg("greedy"),
            "(actions int64 [rows], log_probs float64 [rows]): sampled with the counter generator keyed by "
            "(seeds[r], agent, ks[r], stream), or greedy (argmax of q, log_prob 0).");
    m.def(
        "noise_normals",
        [](int64_t seed, int64_t n) {
            aope::PyRandom rng;
            rng.seed(seed);
            py::array_t<double> out(n);
            for (int64_t i = 0; i < n; ++i) out.mutable_data()[i] = rng.normalvariate(0.0, 0.2);
            return out;
        },
        py::arg("seed"), py::arg("n"),
        "The first n noise draws normalvariate(0, 0.2) after random.seed(seed), as the simulator makes them.");
}

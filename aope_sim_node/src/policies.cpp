#include "policies.hpp"

#include <algorithm>
#include <cctype>
#include <exception>
#include <sstream>
#include <stdexcept>
#include <thread>

#include "counter_rng.hpp"

namespace aope {

namespace {

constexpr char kRuleLetter[4] = {'F', 'P', 'R', 'S'};
constexpr int kRuleCount = 8;

std::invalid_argument bad_spec(const std::string& spec, int agent, const std::string& why) {
    std::ostringstream msg;
    msg << "policy spec '" << spec << "' for " << kProcessNames[agent] << ": " << why
        << " (expected first-valid, last-valid, random, random:N or " << kRuleLetter[agent] << "0.."
        << kRuleLetter[agent] << "7)";
    return std::invalid_argument(msg.str());
}

int parse_small_int(const std::string& text, const std::string& spec, int agent) {
    const auto is_digit = [](char c) { return std::isdigit(static_cast<unsigned char>(c)) != 0; };
    if (text.empty() || text.size() > 9 || !std::all_of(text.begin(), text.end(), is_digit))
        throw bad_spec(spec, agent, "'" + text + "' is not a non-negative integer");
    return std::stoi(text);
}

// §17.1: FR keys on the candidate shipment's items, order lines, or the seed score w_s·shared + w_d·new.
double fr_key(int rule, const double* row) {
    static constexpr int kSeedWeights[4][2] = {{1, 0}, {0, 1}, {1, -1}, {-1, 1}};
    switch (rule) {
        case 0: return row[0];
        case 1: return -row[0];
        case 2: return row[1];
        case 3: return -row[1];
        default: return kSeedWeights[rule - 4][0] * row[2] + kSeedWeights[rule - 4][1] * row[3];
    }
}

// §17.2: rule r orders by (count, distance) or (distance, count), each most/fewest or closest/farthest.
std::pair<double, double> count_distance_key(int rule, const double* row) {
    const double count = row[0], distance = row[1];
    static constexpr double kSign[8][2] = {{+1, -1}, {+1, +1}, {-1, -1}, {-1, +1},
                                           {-1, +1}, {-1, -1}, {+1, +1}, {+1, -1}};
    const bool count_first = rule < 4;
    const double primary = count_first ? count : distance, secondary = count_first ? distance : count;
    return {kSign[rule][0] * primary, kSign[rule][1] * secondary};
}

}  // namespace

AgentPolicy parse_agent_policy(const std::string& spec, int agent) {
    AgentPolicy policy;
    if (spec == "first-valid") {
        policy.kind = AgentPolicy::kFirstValid;
    } else if (spec == "last-valid") {
        policy.kind = AgentPolicy::kLastValid;
    } else if (spec == "random") {
        policy.kind = AgentPolicy::kRandom;
    } else if (spec.rfind("random:", 0) == 0) {
        policy.kind = AgentPolicy::kRandom;
        policy.param = parse_small_int(spec.substr(7), spec, agent);
    } else if (!spec.empty() && spec[0] == kRuleLetter[agent]) {
        policy.kind = AgentPolicy::kRule;
        policy.param = parse_small_int(spec.substr(1), spec, agent);
        if (policy.param >= kRuleCount) throw bad_spec(spec, agent, "rule index outside 0..7");
    } else {
        throw bad_spec(spec, agent, "unknown policy");
    }
    return policy;
}

PolicySet parse_policy_set(const std::string& spec) {
    PolicySet set;
    std::vector<std::string> parts;
    std::stringstream stream(spec);
    for (std::string part; std::getline(stream, part, '-');) parts.push_back(part);
    const bool combination = parts.size() == 4 && std::all_of(parts.begin(), parts.end(), [](const std::string& p) {
                                 return p.size() == 2 && std::isdigit(static_cast<unsigned char>(p[1]));
                             });
    for (int a = 0; a < 4; ++a) set[a] = parse_agent_policy(combination ? parts[a] : spec, a);
    return set;
}

int choose_action(const AgentPolicy& policy, const Sim& sim, std::vector<double>& scratch) {
    const auto& mask = sim.mask();
    const int n = int(mask.size());
    switch (policy.kind) {
        case AgentPolicy::kFirstValid:
            for (int a = 0; a < n; ++a)
                if (mask[a]) return a;
            break;
        case AgentPolicy::kLastValid:
            for (int a = n - 1; a >= 0; --a)
                if (mask[a]) return a;
            break;
        case AgentPolicy::kRandom: {
            int n_valid = 0;
            for (int8_t m : mask) n_valid += m != 0;
            if (n_valid == 0) break;
            int64_t index = counter_index(counter_hash(sim.seed(), sim.agent(), sim.k(), policy.param), n_valid);
            for (int a = 0; a < n; ++a)
                if (mask[a] && index-- == 0) return a;
            break;
        }
        case AgentPolicy::kRule: {
            const int stride = kRuleFeatureDims[sim.agent()];
            scratch.assign(size_t(n) * stride, 0.0);
            sim.rule_features(scratch.data(), stride);
            int best = -1;
            std::pair<double, double> best_key{};
            for (int a = 0; a < n; ++a) {
                if (!mask[a]) continue;
                const double* row = scratch.data() + a * stride;
                std::pair<double, double> key = sim.agent() == kFR ? std::make_pair(fr_key(policy.param, row), 0.0)
                                                                   : count_distance_key(policy.param, row);
                if (best < 0 || key > best_key) best = a, best_key = key;  // strict: ties keep the lowest index
            }
            if (best >= 0) return best;
            break;
        }
    }
    std::ostringstream msg;
    msg << "no valid action for " << kProcessNames[sim.agent()] << " at k=" << sim.k() << ", tick " << sim.tick();
    throw std::logic_error(msg.str());
}

void run_episodes(const Orders& orders, const int64_t* seeds, int64_t n, const PolicySet& policies, int n_threads,
                  bool skip_idle_ticks, EpisodeResult* out) {
    if (n_threads < 1) throw std::invalid_argument("run_episodes: n_threads must be >= 1, got " +
                                                   std::to_string(n_threads));
    const int workers = int(std::min<int64_t>(n_threads, std::max<int64_t>(n, 1)));
    std::vector<std::exception_ptr> errors(workers);
    auto work = [&](int w) {
        try {
            Sim sim(orders);
            sim.set_skip_idle_ticks(skip_idle_ticks);
            std::vector<double> scratch;
            for (int64_t i = w; i < n; i += workers) {
                sim.reset(seeds[i]);
                while (!sim.step(choose_action(policies[sim.agent()], sim, scratch))) {
                }
                out[i].t_end = sim.t_end();
                out[i].decisions = sim.decision_counts();
            }
        } catch (...) {
            errors[w] = std::current_exception();
        }
    };
    if (workers == 1) {
        work(0);
    } else {
        std::vector<std::thread> threads;
        for (int w = 0; w < workers; ++w) threads.emplace_back(work, w);
        for (auto& thread : threads) thread.join();
    }
    for (auto& error : errors)
        if (error) std::rethrow_exception(error);
}

}  // namespace aope

// Built-in policies that run inside the core (sweeps, benchmarks): first-valid, last-valid, random:N with the
// counter-based generator, and the §17 rules (PR1: head-item reading, distance key = 82 − x_head).
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "sim.hpp"

namespace aope {

struct AgentPolicy {
    enum Kind { kFirstValid, kLastValid, kRandom, kRule };
    Kind kind = kFirstValid;
    int param = 0;  // the stream N of random:N, or the rule index 0..7
};

using PolicySet = std::array<AgentPolicy, 4>;

// One agent's spec: "first-valid" | "last-valid" | "random" | "random:N" | the agent's rule letter + 0..7
// (F for FR, P for PC, R for PR1, S for PR2).
AgentPolicy parse_agent_policy(const std::string& spec, int agent);
// "F3-P7-R4-S2", or one agent-independent spec ("random:2") applied to all four agents.
PolicySet parse_policy_set(const std::string& spec);

// The action the policy takes for the sim's pending request (always a valid one).
int choose_action(const AgentPolicy& policy, const Sim& sim, std::vector<double>& scratch);

struct EpisodeResult {
    int t_end = 0;
    std::array<int, 4> decisions{};
};

// Plays one episode per seed with `n_threads` worker threads (each with its own Sim).
void run_episodes(const Orders& orders, const int64_t* seeds, int64_t n, const PolicySet& policies, int n_threads,
                  bool skip_idle_ticks, EpisodeResult* out);

}  // namespace aope

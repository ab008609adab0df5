#!/usr/bin/env bash
# Learned-policy inference: µs per act_batch of 16 rows and per act(), and lockstep episodes, on LM and HM:
# scripts/bench_learned.sh [--json out.json] [--batch 16]
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_agents.bench.bench_learned "$@"

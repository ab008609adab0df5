#!/usr/bin/env bash
# The PettingZoo environment's overhead per decision against our own driver:
# scripts/bench_pettingzoo.sh [--orders LM,HM] [--episodes 10] [--repeats 5] [--json out.json] (--help lists them)
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.bench.bench_pettingzoo "$@"

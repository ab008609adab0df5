#!/usr/bin/env bash
# One deployment for many episodes, every node's RSS sampled by PID; growth per 1,000 episodes after a warm-up:
# scripts/soak.sh --episodes N [--policy SPEC] [--record DIR] [--serve [--bag-per-request]] [--every K] [--json F] [--png F]
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.bench.soak "$@"

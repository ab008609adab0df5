#!/usr/bin/env bash
# Recording figures: bench_mcap.sh [--json out.json] (python -m aope_trainer.bench.bench_mcap; --help lists the options).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.bench.bench_mcap "$@"

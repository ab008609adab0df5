#!/usr/bin/env bash
# python -m aope_trainer.bench.bench_parallel_runs in the project venv; arguments are passed on (--help lists them).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.bench.bench_parallel_runs "$@"

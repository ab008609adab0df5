#!/usr/bin/env bash
# Seconds per training iteration and its split, per framework and order set:
# bench_train.sh --json OUT (python -m aope_trainer.bench.bench_train; --help lists every option).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.bench.bench_train "$@"

#!/usr/bin/env bash
# Headless collection to a bag directory: collect.sh --orders LM --policy SPEC --episodes N --seed S --out DIR
# (python -m aope_trainer.data.collector; --help lists every option).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.data.collector "$@"

#!/usr/bin/env bash
# What a checkpoint's critics make of a bag's transitions (python -m aope_trainer.evaluation.critic_probe).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.evaluation.critic_probe "$@"

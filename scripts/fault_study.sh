#!/usr/bin/env bash
# python -m aope_trainer.evaluation.fault_study in the project venv: SIGKILLed and stalled agents on a paced, recorded
# deployment with --respawn --fallback, against a no-fault control and headless evaluate.sh (--help lists the options).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.evaluation.fault_study "$@"

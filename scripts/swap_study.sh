#!/usr/bin/env bash
# python -m aope_trainer.evaluation.swap_study in the project venv: the CDSC -> ILLR policy-swap study, headless or
# live on a serving ROS deployment (--over ros); arguments are passed on (--help lists them).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.evaluation.swap_study "$@"

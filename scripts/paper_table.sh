#!/usr/bin/env bash
# python -m aope_trainer.evaluation.paper_table in the project venv: the paper's makespan table beside ours, from
# the committed results files; arguments are passed on (--help lists them).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.evaluation.paper_table "$@"

#!/usr/bin/env bash
# PNG learning curves of training runs: plot_training.sh RUN... [--out DIR]
# (python -m aope_trainer.evaluation.plot_training).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.evaluation.plot_training "$@"

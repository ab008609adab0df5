#!/usr/bin/env bash
# PPO training from recorded episodes: train.sh --framework cdsc|cdsc-mc|cdic|ilgr|illr --orders LM --preset paper
#   --iterations N --seed S --out RUN [--lam L] [--workers W] [--eval-every K] [--from BAG|DIR] [--resume]
# (python -m aope_trainer.train: aope_trainer.train.run; --help lists every option).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.train "$@"

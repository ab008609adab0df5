#!/usr/bin/env bash
# python -m aope_trainer.render.render in the project venv: render.sh BAG [--episode I] [--out DIR] [--fps F]
# [--speed X] [--format mp4|gif], or --orders LM --seed S --policy SPEC, or --compare SPEC_A,SPEC_B --seed S.
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.render.render "$@"

#!/usr/bin/env bash
# The simulator node and the four agent nodes as five processes: one result line per episode, clean stop.
# scripts/launch.sh [--orders LM] [--seed 1] [--episodes 1] [--policy SPEC] [--real-time-factor 0]
#                   [--summary out.json] [--trace DIR] [--record DIR]   (--help lists every option)
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_agents.deploy.launch "$@"

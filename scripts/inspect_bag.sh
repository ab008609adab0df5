#!/usr/bin/env bash
# Topics, counts, episodes and lost messages of a bag: inspect_bag.sh DIR [--json out.json] [--salvage]
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_sim_node.recording.inspect_bag "$@"

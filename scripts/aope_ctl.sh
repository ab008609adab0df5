#!/usr/bin/env bash
# Stand-ins for the ros2 CLI: aope_ctl.sh topics | echo TOPIC [-n N] | param list|get|set NODE [NAME [VALUE]]
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_sim_node.ros.ctl "$@"

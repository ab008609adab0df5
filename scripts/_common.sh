# Sourced by every script in scripts/: makes sure the venv is set up and sets the loopback-only defaults.
set -euo pipefail
AOPE_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bash "$AOPE_ROOT/scripts/setup.sh"
PY="$AOPE_ROOT/.venv/bin/python"
# loopback only unless the user overrides it on purpose (STACK.md)
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
export PYTHONPATH="$AOPE_ROOT${PYTHONPATH:+:$PYTHONPATH}"

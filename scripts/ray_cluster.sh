#!/usr/bin/env bash
# A Ray cluster on this machine, on loopback only: ray_cluster.sh start [--nodes N] [--dir DIR] (the address is the
# last line) and ray_cluster.sh stop [--dir DIR] (by the PIDs start recorded in DIR) — aope_trainer.data.ray_cluster.
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_trainer.data.ray_cluster "$@"

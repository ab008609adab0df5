#!/usr/bin/env bash
# Record every AOPE topic and /clock of a running deployment: record.sh DIR [--orders LM] [--instance /ns]
# Stops on SIGINT/SIGTERM (Ctrl-C), closing the bag properly; exit 1 when a recorded episode is incomplete (a message
# lost, or no end). Started before a launch, it records the whole run (the simulator waits for it).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
usage() { echo "usage: record.sh DIR [--orders SPEC] [--locations FILE] [--instance /ns]" >&2; exit 2; }
case ${1:-} in
  -h|--help) echo "usage: record.sh DIR [--orders SPEC] [--locations FILE] [--instance /ns]"; exit 0 ;;
  ""|-*) usage ;;
esac
out=$1; shift
params=(-p "output:=$out")
remaps=()
while [ $# -gt 0 ]; do
  case $1 in
    --orders) params+=(-p "orders:=$2"); shift 2 ;;
    --locations) params+=(-p "locations:=$2"); shift 2 ;;
    --instance) remaps+=(-r "__ns:=${2%/}/aope"); shift 2 ;;
    *) usage ;;
  esac
done
exec "$PY" -m aope_sim_node.recording.recorder --ros-args "${params[@]}" "${remaps[@]}"

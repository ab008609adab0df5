#!/usr/bin/env bash
# Record every AOPE topic and /clock of a running deployment: record.sh DIR [--orders LM] [--instance /ns]
# Stops on SIGINT/SIGTERM (Ctrl-C), closing the bag properly; exit 1 when a recorded episode is incomplete (a message
# lost, or no end). Started before a launch, it records the whole run (the simulator waits for it).
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
synopsis="usage: record.sh DIR [--orders SPEC] [--locations FILE] [--t-ofs KSEC] [--instance /ns]"
usage() { echo "$synopsis (see --help)" >&2; exit 2; }
case ${1:-} in
  -h|--help)
    cat <<HELP
$synopsis

Records every AOPE topic and /clock of a running deployment into the new bag directory DIR (rosbag2 MCAP:
metadata.yaml + .mcap files), until SIGINT or SIGTERM (Ctrl-C), then closes the bag properly.

  DIR              bag directory to create (it must not exist yet, or be empty)
  --orders SPEC    the deployment's order set, embedded in the bag: LM (default) | HM | PATH.csv |
                   generated:low-mix:SEED | generated:high-mix:SEED
  --locations FILE storage-location file, for --orders PATH.csv
  --t-ofs KSEC     the deployment's t_ofs (launch.sh --t-ofs), embedded with the orders (default: the order set's own)
  --instance /ns   the deployment's instance namespace (as launch.sh --instance)

The simulator's episode ends list what it published; the recorder checks its bag against them and reports lost
messages on exit. Exit codes: 0 recorded without loss, 1 messages were lost, 2 bad arguments.
HELP
    exit 0 ;;
  ""|-*) usage ;;
esac
out=$1; shift
params=(-p "output:=$out")
remaps=()
while [ $# -gt 0 ]; do
  case $1 in
    --orders) params+=(-p "orders:=$2"); shift 2 ;;
    --locations) params+=(-p "locations:=$2"); shift 2 ;;
    --t-ofs) params+=(-p "t_ofs:=$2"); shift 2 ;;
    --instance) remaps+=(-r "__ns:=${2%/}/aope"); shift 2 ;;
    *) usage ;;
  esac
done
exec "$PY" -m aope_sim_node.recording.recorder --ros-args "${params[@]}" "${remaps[@]}"

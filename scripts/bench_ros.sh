#!/usr/bin/env bash
# Decision round trips and episode wall time over ROS (five processes, a rule policy) against headless:
# scripts/bench_ros.sh [--json out.json] [--episodes 10]
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_agents.bench.bench_ros "$@"

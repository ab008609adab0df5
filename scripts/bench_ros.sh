#!/usr/bin/env bash
# Decision round trips, episode wall time and start-up over ROS (five processes; rules or --policy) against headless:
# scripts/bench_ros.sh [--json out.json] [--episodes 10] [--policy SPEC [--orders LM]]
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_agents.bench.bench_ros "$@"

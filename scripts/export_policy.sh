#!/usr/bin/env bash
# python -m aope_agents.learned.export in the project venv: export_policy.sh POLICY --orders O --format authors --out DIR
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
exec "$PY" -m aope_agents.learned.export "$@"

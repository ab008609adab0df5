#!/usr/bin/env bash
# Runs the test suite in the venv; extra arguments go to pytest.
source "$(dirname "${BASH_SOURCE[0]}")/_common.sh"
cd "$AOPE_ROOT"
exec "$PY" -m pytest "$@"

#!/usr/bin/env bash
# Creates .venv with the pinned requirements and builds the compiled core. Idempotent: when neither the
# requirements nor the core's sources changed since the last run it returns at once (a hash check).
set -euo pipefail
case ${1:-} in
  -h|--help)
    cat <<'HELP'
usage: scripts/setup.sh

Creates .venv in the repository with the pinned requirements.txt (ROS 2 Jazzy wheels, numpy, torch, mcap, ...)
and builds the compiled simulator core (scikit-build-core). Every other script runs it first; when neither the
requirements nor the core's sources changed since the last run it returns at once. AOPE_PYTHON picks the
interpreter that creates the venv (default python3, 3.11). Takes no arguments.
HELP
    exit 0 ;;
  "") ;;
  *) echo "setup.sh: unexpected argument '$1' (see --help)" >&2; exit 2 ;;
esac
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv"
python_bin=${AOPE_PYTHON:-python3}

hash_of() { cat "$@" 2>/dev/null | sha256sum | cut -d' ' -f1; }
req_hash=$(hash_of "$root/requirements.txt")
core_hash=$(cd "$root" && hash_of pyproject.toml CMakeLists.txt aope_sim_node/src/* aope_trainer/ppo/src/*)

if [ -x "$venv/bin/python" ] && [ "$(cat "$venv/.aope-req" 2>/dev/null)" = "$req_hash" ] \
   && [ "$(cat "$venv/.aope-core" 2>/dev/null)" = "$core_hash" ]; then
  exit 0
fi

mkdir -p "$venv"
exec 9>"$venv/.aope-setup.lock"
flock 9
# another process may have finished the same work while we waited for the lock
if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating $venv" >&2
  "$python_bin" -m venv "$venv"
fi
if [ "$(cat "$venv/.aope-req" 2>/dev/null)" != "$req_hash" ]; then
  echo "setup: installing pinned requirements" >&2
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$root/requirements.txt" 2> >(grep -v "^WARNING: Location" >&2)
  echo "$req_hash" > "$venv/.aope-req"
  rm -f "$venv/.aope-core"
fi
if [ "$(cat "$venv/.aope-core" 2>/dev/null)" != "$core_hash" ]; then
  echo "setup: building the compiled core" >&2
  (cd "$root" && "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-build-isolation --no-deps -e . 2> >(grep -v "^WARNING: Location" >&2))
  echo "$core_hash" > "$venv/.aope-core"
fi

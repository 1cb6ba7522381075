#!/usr/bin/env bash
# The project's test command: set up the environment, then run the suite.
#   scripts/test.sh [--blender 5.3|4.2] [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."
SETUP_ARGS=()
if [ "${1:-}" = "--blender" ]; then SETUP_ARGS=(--blender "$2"); shift 2; fi
bash scripts/setup.sh "${SETUP_ARGS[@]}"
case "${SETUP_ARGS[1]:-5.3}" in 4.2) VENV="${VENV:-.venv-bpy42}" ;; *) VENV="${VENV:-.venv}" ;; esac
exec "$VENV/bin/python" -m pytest "$@"

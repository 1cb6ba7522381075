#!/usr/bin/env bash
# Create a virtual environment with Blender-as-a-module (bpy) and everything the
# tests, the CLI and the bench need.  Idempotent: a second run only checks.
#
#   scripts/setup.sh                 # .venv/ with bpy 5.3 (Python 3.13)
#   scripts/setup.sh --blender 4.2   # .venv-bpy42/ with bpy 4.2 LTS (Python 3.11)
#   VENV=path scripts/setup.sh ...   # another folder
set -euo pipefail
cd "$(dirname "$0")/.."

LINE=5.3
while [ $# -gt 0 ]; do
  case "$1" in
    --blender) LINE="$2"; shift 2 ;;
    *) echo "setup.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
case "$LINE" in
  5.3) PYV=3.13; BPY="bpy==5.3.1"; DEFAULT_VENV=.venv ;;
  4.2) PYV=3.11; BPY="bpy>=4.2,<4.3"; DEFAULT_VENV=.venv-bpy42 ;;
  *) echo "setup.sh: --blender takes 5.3 or 4.2" >&2; exit 2 ;;
esac
VENV="${VENV:-$DEFAULT_VENV}"

find_python() {
  # bpy wheels exist for exactly one Python per Blender line.
  local v="$1" c
  for c in "python$v" "$(command -v pyenv >/dev/null 2>&1 && echo "$(pyenv root)")/versions/$v"*/bin/python"$v" \
           "$HOME/.pyenv/versions/$v"*/bin/python"$v" /usr/bin/python"$v" /usr/local/bin/python"$v"; do
    [ -n "$c" ] || continue
    if "$c" -c "import sys; sys.exit(0 if sys.version_info[:2] == tuple(map(int, '$v'.split('.'))) else 1)" >/dev/null 2>&1; then
      echo "$c"; return 0
    fi
  done
  return 1
}

if [ ! -x "$VENV/bin/python" ]; then
  PY="$(find_python "$PYV")" || {
    echo "setup.sh: Blender $LINE as a Python module (bpy) needs Python $PYV, and none was found." >&2
    echo "          Install Python $PYV (e.g. 'pyenv install $PYV') and run this again." >&2
    exit 3
  }
  echo "setup.sh: creating $VENV with $PY ($BPY)"
  "$PY" -m venv "$VENV"
fi

STAMP="$VENV/.cloud_inverse_setup"
WANT="$BPY $(cat requirements-dev.txt | tr '\n' ' ')"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q "$BPY" -r requirements-dev.txt
  echo "$WANT" > "$STAMP"
fi
"$VENV/bin/python" -c "import bpy, numpy, cv2, pyopencl; print('setup.sh: ok, Blender', bpy.app.version_string, 'in $VENV')"

# pocl 3.0 (the PyPI wheel, bundled in the extension) lists the CPU but builds no kernel
# where its LLVM does not know the CPU (AMD Zen 5: "unknown target CPU 'generic'"); the
# code then uses NumPy and the OpenCL tests skip. Debian's pocl builds for a fixed
# kernel-library CPU and works there, so install it where we can.
ocl_reason() {
  "$VENV/bin/python" -c "import sys; from cloud_inverse.core.precompute.backends import opencl_backend as o
sys.exit(0) if o.devices() else print(o.no_device_reason())" 2>&1 | tail -1
}
WHY="$(ocl_reason)"
if [ -n "$WHY" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup.sh: $WHY; installing Debian's pocl-opencl-icd"
    # Wait for another apt (a second setup, unattended upgrades) rather than fail on its
    # lock; a failed install leaves the NumPy fallback and the warning below, not an abort.
    APT=(apt-get -o DPkg::Lock::Timeout=600)
    { "${APT[@]}" update -qq && DEBIAN_FRONTEND=noninteractive "${APT[@]}" install -y -qq pocl-opencl-icd >/dev/null; } \
      || echo "setup.sh: apt-get could not install pocl-opencl-icd" >&2
    WHY="$(ocl_reason)"
  fi
  [ -z "$WHY" ] || echo "setup.sh: warning: $WHY; the NumPy backend is used and the OpenCL tests skip" \
                        "(on Debian/Ubuntu 'apt-get install pocl-opencl-icd' gives a CPU device)" >&2
fi
"$VENV/bin/python" -c "from cloud_inverse.core.precompute.backends import opencl_backend as o
print('setup.sh: OpenCL:', ', '.join(o.devices()) or 'none (NumPy)')"

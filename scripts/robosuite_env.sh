#!/usr/bin/env bash
# Build .venv-robosuite at the repository root: the simulator's own environment for
# benchmarks/robosuite_transfer.py (robosuite needs numpy 1.x, .venv has numpy 2, so the two
# talk across processes). Idempotent: re-installs only when scripts/robosuite-constraints.txt
# changes. Installs the OSMesa library (CPU OpenGL) with apt-get when it is missing and this
# runs as root; otherwise says what to install and stops.
#   scripts/robosuite_env.sh           build (measured: 2.4 min first, 1.1 min from pip's cache)
#   scripts/robosuite_env.sh --check   exit 0 when built and up to date, 1 otherwise; builds nothing
# Run the simulator with MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa
# (benchmarks/robosuite_lift/client.py sets them for its subprocesses).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
env=.venv-robosuite
stamp=$env/.s2-installed
want=$(cat scripts/robosuite-constraints.txt | sha256sum | cut -c1-16)
osmesa_ok() { ldconfig -p 2>/dev/null | grep 'libOSMesa\.so' >/dev/null; }  # no -q: no SIGPIPE under pipefail
if [ "${1:-}" = "--check" ]; then
  [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && osmesa_ok
  exit $?
fi
if ! osmesa_ok; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "robosuite_env: installing libosmesa6 (OSMesa, CPU rendering) with apt-get" >&2
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null
  else
    echo "robosuite_env: error: libOSMesa is missing and this is not root with apt-get;" \
      "install libosmesa6 (Debian/Ubuntu) or your system's OSMesa package, then re-run" >&2
    exit 2
  fi
fi
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
[ -x $env/bin/python ] || "$PY" -m venv $env
$env/bin/python -m pip install --quiet -c scripts/robosuite-constraints.txt \
  -r <(grep -v '^#' scripts/robosuite-constraints.txt)
# A check that it imports and renders: one 16 px frame from an offscreen context.
MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa $env/bin/python -c '
import mujoco, numpy, robosuite
m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>")
r = mujoco.Renderer(m, 16, 16)
d = mujoco.MjData(m); mujoco.mj_forward(m, d); r.update_scene(d); r.render()
assert numpy.__version__.startswith("1."), numpy.__version__
'
echo "$want" > "$stamp"

#!/usr/bin/env bash
# Create .venv at the repository root and install s2-pipeline into it (idempotent).
# torch goes in first from its pinned CPU build; constraints.txt keeps every later install
# from pulling a CUDA build. Re-installs only when pyproject.toml or constraints.txt change.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
stamp=.venv/.s2-installed
want=$(cat pyproject.toml constraints.txt s2-zarr-codecs/pyproject.toml | sha256sum | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -c constraints.txt torch==2.13.0
# The zarr codecs of camera frames are a package of their own (stores open with it and zarr alone).
.venv/bin/python -m pip install --quiet -c constraints.txt -e ./s2-zarr-codecs
.venv/bin/python -m pip install --quiet -c constraints.txt -e '.[dev]'
echo "$want" > "$stamp"

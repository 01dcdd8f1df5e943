#!/usr/bin/env bash
# Build .venv-lerobot: lerobot's own environment, for `benchmarks/export.py --check lerobot`
# and `--speed lerobot` (idempotent). lerobot 0.4.4 pins torch < 2.11 and torchvision < 0.26,
# older than this project's torch 2.13, so it cannot share .venv; the package index serves
# those only as CUDA builds (torch with its nvidia-* wheels: gigabytes), which is why CI does
# not build it and checks the export's files with pyarrow and PyAV instead.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
stamp=.venv-lerobot/.s2-installed
want="lerobot==0.4.4"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
[ -x .venv-lerobot/bin/python ] || "$PY" -m venv .venv-lerobot
.venv-lerobot/bin/python -m pip install --quiet "$want"
echo "$want" > "$stamp"

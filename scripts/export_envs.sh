#!/usr/bin/env bash
# The environments that check exports with the anchors' own readers (tests/exports, benchmarks/
# export.py), each apart from .venv because each pins what .venv cannot share:
#   .venv-zarr2      zarr 2.18 + numcodecs: diffusion_policy's ReplayBuffer is zarr-2 code
#                    (DirectoryStore, copy_store), .venv has zarr 3.
#   .venv-robomimic  robomimic 0.3.0 alone (--no-deps, with termcolor), put on PYTHONPATH beside
#                    .venv: its SequenceDataset needs torch, h5py, numpy and tqdm, which .venv
#                    has; its declared dependencies (torchvision, tensorboard, egl_probe, ...)
#                    are for training and would pull CUDA wheels.
# Usage: scripts/export_envs.sh [zarr2|robomimic]...  (default both; idempotent, a stamp each;
# S2_PYTHON: the Python of .venv, by default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
ZARR2="zarr==2.18.7 numcodecs==0.15.1 numpy<2.3"
ROBOMIMIC="robomimic==0.3.0 termcolor==2.5.0"
want=("$@")
[ ${#want[@]} -gt 0 ] || want=(zarr2 robomimic)
for env in "${want[@]}"; do
  case "$env" in
    zarr2)
      stamp=.venv-zarr2/.s2-installed
      [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$ZARR2" ] && continue
      [ -x .venv-zarr2/bin/python ] || "$PY" -m venv .venv-zarr2
      # shellcheck disable=SC2086
      .venv-zarr2/bin/python -m pip install --quiet $ZARR2
      echo "$ZARR2" > "$stamp"
      ;;
    robomimic)
      stamp=.venv-robomimic/.s2-installed
      [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$ROBOMIMIC" ] && continue
      rm -rf .venv-robomimic
      # shellcheck disable=SC2086
      "${S2_PYTHON:-.venv/bin/python}" -m pip install --quiet --no-deps --target .venv-robomimic $ROBOMIMIC
      echo "$ROBOMIMIC" > "$stamp"
      ;;
    *) echo "scripts/export_envs.sh: unknown environment $env (zarr2 or robomimic)" >&2; exit 2 ;;
  esac
done

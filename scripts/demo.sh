#!/usr/bin/env bash
# The main job on the embedded default: synthetic sample recordings -> `dvc repro` -> stores,
# then `s2 inspect` of every result. Creates and uses .venv at the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/venv.sh
# shellcheck disable=SC1091
source .venv/bin/activate
mkdir -p data/raw
# Samples are deterministic (fixed seeds); they stand in for your own recordings (see README).
[ -f data/raw/scoop_rice.hdf5 ] || s2 sample hdf5 data/raw/scoop_rice.hdf5 --instance rice --demos 8 --seed 1
[ -f data/raw/scoop_cereal.hdf5 ] || s2 sample hdf5 data/raw/scoop_cereal.hdf5 --instance cereal --demos 8 --seed 2
dvc repro
for store in data/imported/*.zarr; do
  s2 inspect "$store"
done

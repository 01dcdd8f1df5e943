#!/usr/bin/env bash
# The main job on the embedded default: synthetic sample recordings and tiny offline models ->
# `dvc repro` -> stores, then `s2 inspect` of every result and a feature preview per variant.
# Creates and uses .venv at the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/venv.sh
# shellcheck disable=SC1091
source .venv/bin/activate
mkdir -p data/raw
# Samples are deterministic (fixed seeds); they stand in for your own recordings (see README).
[ -f data/raw/scoop_rice.hdf5 ] || s2 sample hdf5 data/raw/scoop_rice.hdf5 --instance rice --demos 8 --seed 1
[ -f data/raw/scoop_cereal.hdf5 ] || s2 sample hdf5 data/raw/scoop_cereal.hdf5 --instance cereal --demos 8 --seed 2
[ -d data/raw/scoop_bags ] || s2 sample bags data/raw/scoop_bags --instance rice --seed 3
# Randomly initialised models of the real architectures: the demo runs offline, and says that
# its masks and depth are not meaningful. Real weights: `s2 models download` (see README).
[ -f models/tiny/detector/config.json ] || s2 models tiny models/tiny
dvc repro
# The policies dvc repro trained: S²-Diffusion (train@s2_rice, mask + depth) and the RGB baseline
# (train@rgb_rice), evaluated offline on held-out rice episodes and on cereal; side by side:
dvc metrics show
for store in data/imported/*.zarr; do
  s2 inspect "$store"
done
mkdir -p previews
s2 features data/imported/scoop_rice.zarr --prompt "rice. bowl." --frames 0 20 40 --camera robot0_eye_in_hand_image \
  --models-dir models/tiny --out previews/rice.png
s2 features data/imported/scoop_cereal.zarr --prompt "cereal. bowl." --frames 0 20 40 --camera robot0_eye_in_hand_image \
  --models-dir models/tiny --out previews/cereal.png
echo "demo done: stores in data/imported/, previews in previews/ (smoke models: not meaningful)"

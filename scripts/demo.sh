#!/usr/bin/env bash
# The main job on the embedded default: synthetic sample recordings and tiny offline models ->
# `dvc repro` (import, depth, masks, datasets for every source and variant) -> a description of
# every dataset, the variants' status and a preview per variant in previews/; then the rice
# variant once more from the simulator's own masks and depth, so there is a picture that means
# something beside the smoke models' noise.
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
# Randomly initialised models of the real architectures in weights/ (params.yaml models.dir):
# the demo runs offline, and says that its masks and depth are not meaningful. Real weights:
# `s2 models download --dir weights` where a network exists (see README).
[ -f weights/detector/config.json ] || s2 models tiny weights
dvc repro
for store in data/imported/*.zarr data/datasets/*.zarr; do
  s2 inspect "$store"
done
s2 variant list
# The policies dvc repro trained: S²-Diffusion (train@s2_rice, mask + depth) and the RGB baseline
# (train@rgb_rice), evaluated offline on held-out rice episodes and on cereal; side by side:
dvc metrics show
mkdir -p previews
for dataset in data/datasets/*.zarr; do
  s2 preview "$dataset" --out "previews/$(basename "$dataset" .zarr).png" --force
done
# The sample recordings come from a simulator that knows every pixel's class and distance: the
# same stages build the rice variant from that ground truth (no model) into data/ground_truth/
# (not a DVC output; .gitignore covers it), with the variant's prompt from params.yaml.
gt=data/ground_truth
mkdir -p "$gt"
prompt=$(python -c 'import yaml; print(yaml.safe_load(open("params.yaml"))["variants"]["rice"]["prompt"])')
s2 depth data/imported/scoop_rice.zarr "$gt/scoop_rice_depth.zarr" --method ground_truth --force
s2 segment data/imported/scoop_rice.zarr "$gt/rice_mask.zarr" --prompt "$prompt" --name rice \
  --method ground_truth --force
s2 assemble "$gt/rice.zarr" --imported data/imported/scoop_rice.zarr \
  --depth "$gt/scoop_rice_depth.zarr" --mask "$gt/rice_mask.zarr" --force
s2 preview "$gt/rice.zarr" --out previews/rice_ground_truth.png --force
models="the models in weights/"
[ -f weights/detector/s2_smoke_model.json ] && models="smoke models (random weights: noise, by design)"
echo "demo done: datasets in data/datasets/, previews in previews/"
echo "look here: previews/rice_ground_truth.png is the simulator's ground truth (the mask outlines the rice and the bowls); previews/rice.png is the same frames through $models"

#!/usr/bin/env bash
# Lint, type-check and run the test suite. Creates and uses .venv at the repository root.
#   scripts/test.sh            everything (what CI runs), building .venv-robosuite first
#   scripts/test.sh --fast     lint, types and the tests that need no Ray cluster, no dvc repro,
#                              no training and at most a second each (about 3 minutes on 2 quiet
#                              cores with mypy's cache warm): while you work
# Other arguments go to pytest (e.g. scripts/test.sh --fast tests/store -x).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/venv.sh
select=()
if [ "${1:-}" = "--fast" ]; then
  shift
  select=(-m "not slow")
else
  # The robosuite benchmark's simulator environment (about 1-2.5 minutes the first time, then
  # nothing); its tests skip, naming the script, when it cannot be built (no network, not root).
  scripts/robosuite_env.sh || echo "test.sh: .venv-robosuite not built; the robosuite tests skip" >&2
fi
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/python -m pytest "${select[@]}" "$@"

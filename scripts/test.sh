#!/usr/bin/env bash
# Lint, type-check and run the test suite. Creates and uses .venv at the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/venv.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/python -m pytest "$@"

#!/usr/bin/env bash
# One command from a fresh clone: set up with the dev tools, lint, type-check, run every test.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
.venv/bin/ruff check wildsplat tests benchmarks
.venv/bin/ruff format --check wildsplat tests benchmarks
.venv/bin/mypy wildsplat
exec .venv/bin/pytest "$@"

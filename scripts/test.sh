#!/usr/bin/env bash
# One command from a fresh clone: set up with the dev tools, lint, type-check, run every test.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
# The browser tests drive Debian's Chromium; without it (not root, no apt) they skip and say why.
if ! command -v chromium >/dev/null && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && apt-get install -y -qq chromium >/dev/null) || echo "could not install chromium: the browser tests will skip"
fi
.venv/bin/ruff check wildsplat tests benchmarks
.venv/bin/ruff format --check wildsplat tests benchmarks
.venv/bin/mypy wildsplat
exec .venv/bin/pytest "$@"

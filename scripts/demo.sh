#!/usr/bin/env bash
# One command from a fresh clone: set up, then run the main job on the synthetic scene.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/wildsplat demo "$@"

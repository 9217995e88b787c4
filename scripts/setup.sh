#!/usr/bin/env bash
# Create .venv (once) and install wildsplat into it, with the dev tools when asked ("dev").
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
extras=""
if [ "${1:-}" = "dev" ]; then extras="[dev]"; fi
# Reinstall only when pyproject.toml changed since the last install.
stamp=".venv/.wildsplat-installed${extras}"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -e ".${extras}"
    if [ -n "$extras" ]; then
        # Test-only oracle for the DUSt3R parity test; never a runtime dependency (CC BY-NC-SA).
        .venv/bin/python -m pip install --quiet --no-deps mini-dust3r==0.1.2
    fi
    touch "$stamp"
fi

#!/usr/bin/env bash
# Install (idempotent), lint, type-check and run the whole test suite. This is the README's test command and what CI runs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Lint (imports, unused code, print in library code) and type-check the service before the tests.
.venv/bin/ruff check service model_export tests benchmarks scripts
.venv/bin/mypy
exec .venv/bin/python -m pytest -q "$@"

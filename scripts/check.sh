#!/usr/bin/env bash
# The static checks that run before the tests (in .ci/run and the README's test command):
# ruff (lint and format), mypy on ravla/, and import-linter's layer contracts. Configured in
# pyproject.toml; the tools come with the `test` extra (scripts/setup.sh --test).
# PYTHON picks another interpreter than .venv/bin/python (its bin/ holds the tools too).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
BIN=$(dirname "$PY")
echo "== ruff check"
"$PY" -m ruff check .
echo "== ruff format --check"
"$PY" -m ruff format --check .
echo "== mypy ravla"
"$PY" -m mypy
echo "== lint-imports"
"$BIN/lint-imports" --no-logo

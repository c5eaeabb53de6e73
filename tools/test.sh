#!/usr/bin/env bash
# Set up the development environment (if needed) and run every check: lint, format,
# types, import layers (docs/design.md §1), tests. This is the README's test command and
# what .ci/run runs.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev]'
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/lint-imports
.venv/bin/pytest -q "$@"
echo "dadhil: to run the README's commands in this shell: source .venv/bin/activate" >&2

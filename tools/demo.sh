#!/usr/bin/env bash
# Set up (if needed) and run the main job. Until the real-time HIL loop lands, the main
# job is the offline ablation on the paper scenario: out/compare.{md,json,png}.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e .
.venv/bin/dadhil compare --scenario paper --out out "$@"

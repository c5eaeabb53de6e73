#!/usr/bin/env bash
# Set up (if needed) and run the main job: the HIL demo. The firmware emulator runs as a
# separate process on a private unixcan bus, the real-time controller drives it at 1 kHz
# for the paper scenario, and both stop cleanly; the summary goes to out/hil.json.
# (dadhil hil's encoder timeout defaults to 45 ms: this shared VM stalls processes for
# several ms at times, see README; a rig run with dadhil run keeps 3 periods.)
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e .
mkdir -p out
.venv/bin/dadhil hil --scenario paper --duration 10 --json out/hil.json "$@"
echo "dadhil: to run the README's commands in this shell: source .venv/bin/activate" >&2

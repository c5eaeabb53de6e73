#!/usr/bin/env bash
# Run a command inside a QEMU micro-VM with SocketCAN and vcan0 up, on this host's
# own file system (read-only, tmpfs overlay), in the current directory; exits with
# the command's status. How it works and its limits: the header of tools/vm/vm.py.
#   tools/vm/run-in-vm.sh [--timeout S] [--keep] [--] CMD [ARG...]
set -euo pipefail
exec python3 "$(dirname "$0")/vm.py" "$@"

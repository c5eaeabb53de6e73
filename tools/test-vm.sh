#!/usr/bin/env bash
# The SocketCAN tests: boot a QEMU micro-VM whose kernel has vcan (this host's has no
# CAN at all), run the emulator and the controller on vcan0 there with candump as an
# independent peer, and check the bus on the host (tests/vm, tools/vm/vm.py).
# Installs the Debian packages it needs when run as root; without them the tests skip
# and say why.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev]'
need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
compgen -G '/boot/vmlinuz-*' >/dev/null || need+=(linux-image-amd64)
[ -x /bin/busybox ] || need+=(busybox-static)
command -v candump >/dev/null || need+=(can-utils)
command -v cpio >/dev/null || need+=(cpio)
if [ ${#need[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ]; then
        echo "installing ${need[*]}"
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
            --no-install-recommends "${need[@]}" >/dev/null; } \
            || echo "warning: could not install ${need[*]}; the VM tests will skip"
    else
        echo "warning: not root, cannot install ${need[*]}; the VM tests will skip"
    fi
fi
# Byte-compile the project once on the host: the guest reads the checkout read-only
# over 9p, and Python at TCG speed would compile every module again in every boot.
.venv/bin/python -m compileall -q src firmware_sim tools/vm >/dev/null
# --durations=0: each test's time (the boot and its steps are in the fixture's lines).
.venv/bin/pytest -q -rs -m vm --durations=0 tests/vm "$@"

"""Guest side of tests/vm/test_socketcan_port_vm.py: the SocketCAN frame port on vcan0.

Run inside the VM (``tools/vm/run-in-vm.sh``, vcan0 up). can-utils are the independent
peers: ``candump -L`` logs the whole bus with the kernel's timestamps, ``cansend`` and
``cangen`` put frames on it. A python-can ``socketcan`` bus with kernel filters for
0x181 and 0x201 is read through :func:`dadhil.bus.port.frame_port`, and a second
python-can bus without filters reads the same frames with ``bus.recv`` as the oracle.
Writes a JSON report to ``$VM_OUT/port.json`` (the host asserts on it and on
``$VM_OUT/port-candump.log``)::

    tools/vm/run-in-vm.sh sh -c 'PYTHONPATH=src:. python tools/vm/port_check.py'
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can

from dadhil.bus.port import SocketcanPort, frame_port

CHANNEL = "vcan0"
FILTERS = [
    {"can_id": 0x181, "can_mask": 0x7FF, "extended": False},
    {"can_id": 0x201, "can_mask": 0x7FF, "extended": False},
]
GEN_COUNT = 20
MARKER = "7FF#454E44"  # the last frame: candump has logged all before it once it shows


def cansend(frame: str) -> None:
    subprocess.run(["cansend", CHANNEL, frame], check=True)


def frames(port: Any, timeout: float = 5.0) -> list[list[Any]]:
    """Every frame the port gives until a quiet ``timeout``-long wait after the first."""
    out = []
    wait = timeout
    while (frame := port.recv_frame(wait)) is not None:
        ident, data, timestamp = frame
        out.append([ident, data.hex(), timestamp])
        wait = 1.0
    return out


def recv_all(bus: can.BusABC) -> list[list[Any]]:
    out = []
    while (msg := bus.recv(1.0)) is not None:
        out.append(
            [
                msg.arbitration_id,
                msg.data.hex(),
                msg.timestamp,
                msg.is_extended_id,
                msg.is_remote_frame,
                msg.is_error_frame,
            ]
        )
    return out


def main() -> int:
    out_dir = Path(os.environ["VM_OUT"])
    report: dict[str, Any] = {}
    log = open(out_dir / "port-candump.log", "w")  # noqa: SIM115 - closed after candump
    candump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=log)
    time.sleep(0.5)
    with (
        can.Bus(interface="socketcan", channel=CHANNEL, can_filters=FILTERS) as bus,
        can.Bus(interface="socketcan", channel=CHANNEL) as oracle,
    ):
        port = frame_port(bus)
        report["port_type"] = type(port).__name__
        report["kernel_filtered"] = bool(getattr(bus, "_is_filtered", False))
        assert isinstance(port, SocketcanPort)
        report["empty_wait"] = port.recv_frame(0.1)

        # 1. what the kernel filters pass, what the port skips
        for frame in (
            "181#0102030405060708",
            "555#DEADBEEF",  # not ours: the kernel drops it
            "12345678#11",  # extended: not ours either
            "201#R",  # remote frame with our ID: the kernel passes it, the port skips it
            "201#",  # empty data frame with our ID
            "181#A0A1",
        ):
            cansend(frame)
        report["filtered"] = frames(port)

        # 2. cangen: random data on 0x181, the timestamps against recv's and candump's
        subprocess.run(
            ["cangen", CHANNEL, "-I", "181", "-L", "8", "-D", "r", "-n", str(GEN_COUNT), "-g", "5"],
            check=True,
        )
        report["generated"] = frames(port)

        # 3. filters set later: the kernel's are replaced by python-can's set_filters
        bus.set_filters([{"can_id": 0x555, "can_mask": 0x7FF, "extended": False}])
        report["kernel_filtered_after"] = bool(getattr(bus, "_is_filtered", False))
        cansend("181#00")
        cansend("555#CAFE")
        report["refiltered"] = frames(port)

        # 4. spin_from: a frame after the spin began is found by the spin
        start = time.perf_counter()
        sender = subprocess.Popen(["sh", "-c", f"sleep 0.3; cansend {CHANNEL} 555#5050"])
        spun = port.recv_frame(10.0, spin_from=start + 0.1)
        sender.wait()
        report["spun"] = None if spun is None else [spun[0], spun[1].hex(), spun[2]]
        report["spun_after_s"] = time.perf_counter() - start

        # 5. send_frame: candump must log it (and the oracle receive it)
        port.send_frame(0x101, bytes.fromhex("1122334455667788"))
        port.send_frame(0x7FF, b"")
        try:
            port.send_frame(0x800, b"")
            report["bad_id_error"] = None
        except can.CanError as exc:
            report["bad_id_error"] = type(exc).__name__
        cansend(MARKER)
        report["oracle"] = recv_all(oracle)

    for _ in range(100):  # candump logs each frame as it reads it
        if "7FF#454E44" in (out_dir / "port-candump.log").read_text():
            break
        time.sleep(0.1)
    candump.send_signal(signal.SIGINT)
    candump.wait(10)
    log.close()
    (out_dir / "port.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

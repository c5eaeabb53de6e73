"""Guest side of tests/vm: python-can's socketcan bus against can-utils on vcan0.

Run inside the VM (tools/vm/socketcan-check.sh runs it): ``cansend`` (an
independent process, can-utils) puts an ENC_POS frame made by the dadhil codec on
``vcan0``; a python-can ``socketcan`` bus must receive it and the dadhil receiver
must decode it to the same values. Then this bus sends a DRV1_CMD, which
``candump`` (started by the shell script) must log. Writes a JSON report to argv[1].
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import can

from dadhil.protocol.codec import Codec
from dadhil.protocol.values import DriveCommand, DriveMode, EncoderPosition, EncoderStatus


def main() -> int:
    report: dict[str, object] = {}
    codec = Codec.load()
    sent = EncoderPosition(123456, -1.234, EncoderStatus(0))
    data = codec.encoder("ENC_POS").encode(sent)
    rx = codec.receiver("CTRL")
    with can.Bus(interface="socketcan", channel="vcan0", can_filters=rx.can_filters()) as bus:
        report["channel_info"] = bus.channel_info
        t0 = time.perf_counter()
        subprocess.run(["cansend", "vcan0", f"181#{data.hex().upper()}"], check=True)
        msg = bus.recv(5.0)
        report["recv_after_cansend_s"] = time.perf_counter() - t0
        if msg is None:
            report["received"] = None
        else:
            report["received"] = {
                "id": msg.arbitration_id,
                "data": msg.data.hex(),
                "extended": msg.is_extended_id,
                "dlc": msg.dlc,
            }
            name, value = rx.decode(msg.arbitration_id, msg.data)
            report["decoded_name"] = name
            report["decoded"] = list(value) if isinstance(value, tuple) else value
            report["sent"] = list(sent)
            report["decoded_equal"] = value == sent
        cmd = codec.encoder("DRV1_CMD").encode(DriveCommand(0.0125, DriveMode.DISABLE))
        bus.send(can.Message(arbitration_id=0x101, data=cmd, is_extended_id=False))
        report["drv1_cmd_sent"] = cmd.hex().upper()
    with open(sys.argv[1], "w") as f:
        json.dump(report, f, indent=2, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())

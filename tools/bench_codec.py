"""Benchmark one control cycle of the dadhil codec against plain cantools.

One cycle is what the controller does per encoder sample: decode one ENC_POS
frame with its E2E check (CRC, DLC, alive counter) and encode the two drive
commands with counter and CRC. The cantools column does the same work with
``cantools`` encode/decode and the reference CRC of :mod:`dadhil.protocol.crc`; it is
the baseline the generated codec has to beat.

Each figure is the median over ``--repeat`` runs of ``--iterations`` cycles,
with the garbage collector off (as :mod:`timeit` does), in microseconds per
cycle including the Python loop itself. Usage::

    python tools/bench_codec.py --json out/bench_codec.json

Limits: single-threaded wall time on an otherwise idle machine; it measures
the codec only, not the bus.
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dadhil.errors import ProtocolError
from dadhil.protocol import crc
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import DriveMode

BUDGET_US = 3.0
"""Target for one dadhil cycle (issue requirement)."""


def _time_per_call(loop: Callable[[int], None], iterations: int, repeat: int) -> float:
    """Median microseconds per iteration of ``loop(n)`` over ``repeat`` runs."""
    # Whole rounds of 16 frames, so every run continues the counter sequence.
    iterations = max(16, iterations - iterations % 16)
    samples = []
    enabled = gc.isenabled()
    gc.disable()
    try:
        loop(max(16, (iterations // 10) - (iterations // 10) % 16))  # warm up
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            loop(iterations)
            samples.append((time.perf_counter_ns() - t0) / iterations / 1000.0)
    finally:
        if enabled:
            gc.enable()
    return statistics.median(samples)


def _build_loops(codec: Codec) -> dict[str, Callable[[int], None]]:
    enc_pos = codec.message("ENC_POS")
    cmd1, cmd2 = codec.message("DRV1_CMD"), codec.message("DRV2_CMD")
    sender = codec.encoder("ENC_POS")
    # 16 consecutive frames, so the receiver sees counter steps of one forever.
    frames = [sender.pack(1000 + i, 0.5 + 0.01 * i, 0) for i in range(16)]
    torques = [0.05 * (i - 8) for i in range(16)]

    rx = codec.receiver("CTRL")
    unpack = rx.unpack
    enc_id = enc_pos.frame_id
    pack1 = codec.encoder("DRV1_CMD").pack
    pack2 = codec.encoder("DRV2_CMD").pack

    def dadhil_cycle(n: int) -> None:
        for i in range(n):
            _name, _values = unpack(enc_id, frames[i & 15])
            t = torques[i & 15]
            pack1(t, 1)
            pack2(-t, 1)

    rx_direct = codec.receiver("CTRL")
    unpack_enc = rx_direct.unpacker("ENC_POS")

    def dadhil_cycle_direct(n: int) -> None:
        for i in range(n):
            unpack_enc(frames[i & 15])
            t = torques[i & 15]
            pack1(t, 1)
            pack2(-t, 1)

    rx_typed = codec.receiver("CTRL")
    decode_typed = rx_typed.decode
    enc1, enc2 = codec.encoder("DRV1_CMD"), codec.encoder("DRV2_CMD")
    from dadhil.protocol.values import DriveCommand

    torque_mode = DriveMode.TORQUE

    def dadhil_cycle_typed(n: int) -> None:
        for i in range(n):
            decode_typed(enc_id, frames[i & 15])
            t = torques[i & 15]
            enc1.encode(DriveCommand(t, torque_mode))
            enc2.encode(DriveCommand(-t, torque_mode))

    rx_dec = codec.receiver("CTRL")
    unpack_only = rx_dec.unpack

    def dadhil_decode(n: int) -> None:
        for i in range(n):
            unpack_only(enc_id, frames[i & 15])

    def dadhil_encode(n: int) -> None:
        for i in range(n):
            pack1(torques[i & 15], 1)

    # cantools baseline: same work, same CRC (the reference table loop).
    db = codec.database
    enc_msg = db.get_message_by_name(enc_pos.name)
    msg1 = db.get_message_by_name(cmd1.name)
    msg2 = db.get_message_by_name(cmd2.name)
    e2e_crc = crc.e2e_crc
    crc_byte1, crc_byte2, crc_byte_enc = cmd1.crc_byte, cmd2.crc_byte, enc_pos.crc_byte
    id1, id2 = cmd1.frame_id, cmd2.frame_id
    state = {"last": -1, "c1": 0, "c2": 0}

    def ct_decode(data: bytes) -> dict[str, Any]:
        if len(data) != enc_pos.length:
            raise ProtocolError("dlc")
        if e2e_crc(enc_id, data, crc_byte_enc) != data[crc_byte_enc]:
            raise ProtocolError("crc")
        values = enc_msg.decode(data, decode_choices=False)
        counter = values["Counter"]
        last = state["last"]
        if last >= 0 and not 0 < (counter - last) & 15 <= 3:
            raise ProtocolError("counter")
        state["last"] = counter
        return values

    def ct_encode(msg: Any, frame_id: int, crc_byte: int, key: str, torque: float) -> bytes:
        counter = state[key]
        data = bytearray(msg.encode({"Torque": torque, "Mode": 1, "Counter": counter, "CRC": 0}))
        data[crc_byte] = e2e_crc(frame_id, data, crc_byte)
        state[key] = (counter + 1) & 15
        return bytes(data)

    def cantools_cycle(n: int) -> None:
        for i in range(n):
            ct_decode(frames[i & 15])
            t = torques[i & 15]
            ct_encode(msg1, id1, crc_byte1, "c1", t)
            ct_encode(msg2, id2, crc_byte2, "c2", -t)

    def cantools_decode(n: int) -> None:
        for i in range(n):
            ct_decode(frames[i & 15])

    def cantools_encode(n: int) -> None:
        for i in range(n):
            ct_encode(msg1, id1, crc_byte1, "c1", torques[i & 15])

    def empty_loop(n: int) -> None:
        for i in range(n):
            frames[i & 15]
            torques[i & 15]

    return {
        "dadhil_cycle_us": dadhil_cycle,
        "dadhil_cycle_direct_us": dadhil_cycle_direct,
        "dadhil_cycle_typed_us": dadhil_cycle_typed,
        "dadhil_decode_enc_pos_us": dadhil_decode,
        "dadhil_encode_cmd_us": dadhil_encode,
        "cantools_cycle_us": cantools_cycle,
        "cantools_decode_enc_pos_us": cantools_decode,
        "cantools_encode_cmd_us": cantools_encode,
        "loop_overhead_us": empty_loop,
    }


_LABELS = {
    "dadhil_cycle_us": "dadhil cycle (unpack by ID + 2 x pack)",
    "dadhil_cycle_direct_us": "dadhil cycle (per-message unpacker)",
    "dadhil_cycle_typed_us": "dadhil cycle (typed decode/encode)",
    "dadhil_decode_enc_pos_us": "dadhil decode ENC_POS + E2E",
    "dadhil_encode_cmd_us": "dadhil encode DRV1_CMD + E2E",
    "cantools_cycle_us": "cantools cycle (same work)",
    "cantools_decode_enc_pos_us": "cantools decode ENC_POS + E2E",
    "cantools_encode_cmd_us": "cantools encode DRV1_CMD + E2E",
    "loop_overhead_us": "empty loop (included in all rows)",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, metavar="OUT.json", help="write the figures here")
    parser.add_argument("--dbc", type=Path, default=None, help="DBC file (default: packaged)")
    parser.add_argument("--iterations", type=int, default=20000, help="cycles per run")
    parser.add_argument("--repeat", type=int, default=7, help="runs; the median is kept")
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.repeat < 1:
        parser.error("--iterations and --repeat must be positive")

    codec = Codec.load(args.dbc)
    loops = _build_loops(codec)
    result: dict[str, Any] = {
        name: round(_time_per_call(loop, args.iterations, args.repeat), 4)
        for name, loop in loops.items()
    }
    result["speedup"] = round(result["cantools_cycle_us"] / result["dadhil_cycle_us"], 2)
    result["budget_us"] = BUDGET_US
    result["within_budget"] = result["dadhil_cycle_us"] <= BUDGET_US
    result["iterations"] = max(16, args.iterations - args.iterations % 16)
    result["repeat"] = args.repeat
    result["python"] = sys.version.split()[0]
    result["implementation"] = platform.python_implementation()
    result["machine"] = platform.machine()
    result["dbc"] = codec.path

    width = max(len(label) for label in _LABELS.values())
    print(f"{'case':<{width}}  us/cycle")
    for key, label in _LABELS.items():
        print(f"{label:<{width}}  {result[key]:8.3f}")
    verdict = "within" if result["within_budget"] else "OVER"
    print(
        f"speedup x{result['speedup']}; dadhil cycle {verdict} the {BUDGET_US} us budget "
        f"(median of {args.repeat} x {args.iterations})"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

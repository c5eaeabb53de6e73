"""Benchmark the ``.mcap`` bus log writer against python-can's BLF writer, and MCAP engines.

What it measures. ``--frames`` (200,000) frames of the dadhil bus as the rig
sends them (ENC_POS, DRV1_CMD and DRV2_CMD every 1 ms with send jitter, the
drives' status at 100 Hz, the heartbeat at 10 Hz; valid E2E from the codec;
``time.time()``-like float timestamps) are written

* through ``can.Logger("x.mcap", decode=False)`` (:class:`dadhil.bus.mcaplog.McapWriter`:
  raw frames only, as BLF holds): ``mcap_fps``, ``mcap_bytes``;
* through ``can.Logger("x.blf")`` (python-can's BLF, zlib level 6): ``blf_fps``, ``blf_bytes``;
* through ``can.Logger("x.mcap")`` with its defaults (the decoded signal topics
  too, one JSON record per frame): ``mcap_decode_fps``, ``mcap_decode_bytes``;
* and, for the choice of the engine, the same CDR frames (the same bytes, checked)
  through each MCAP writer with zstd and lz4 chunks, from one plain loop (no
  python-can listener around it): ``engines``. ``dadhil`` is
  :class:`~dadhil.bus.mcaplog.McapFile` (the ``mcap`` package's records, its
  own message records), ``dadhil/.../fused`` the same with record and CDR in
  one ``struct`` call (:func:`~dadhil.bus.mcaplog.frame_record_packer`, as
  McapWriter does); ``mcap`` is the ``mcap`` package's ``Writer``;
  ``foxglove`` is the Foxglove SDK's ``open_mcap`` (skipped if
  ``foxglove-sdk`` is not installed). With and without message indexes where
  the engine allows it (Foxglove's indexed reader needs them).

Each figure is the median of ``--repeat`` runs, interleaved, in frames per
second of wall time from the first frame to the closed file. Targets:
``mcap_fps >= blf_fps`` and ``mcap_bytes <= 1.5 * blf_bytes``. Usage::

    python tools/bench_record.py --json out/bench_record.json

Limits: one process on a shared machine (the figures move by 10-20 % between
runs); the file is written to ``--dir`` (default a temporary directory), so
the disk's page cache is measured, not the disk.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import platform
import random
import statistics
import struct
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from dadhil.bus import mcaplog
from dadhil.protocol.codec import Codec

FPS_TARGET = 1.0  # mcap_fps >= FPS_TARGET * blf_fps
BYTES_TARGET = 1.5  # mcap_bytes <= BYTES_TARGET * blf_bytes
CHANNEL = "bench0"


def traffic(n: int, seed: int = 1) -> list[can.Message]:
    """``n`` frames of the dadhil bus at 1 kHz, as the emulator and the controller send them."""
    codec = Codec.load()
    names = ("ENC_POS", "DRV1_CMD", "DRV2_CMD", "DRV1_STATUS", "DRV2_STATUS", "CTRL_HEARTBEAT")
    enc = {name: codec.encoder(name, saturate=True) for name in names}
    rng = random.Random(seed)
    t0 = 1_765_000_000.0 + rng.random()
    out: list[can.Message] = []
    k = 0
    while len(out) < n:
        t = t0 + k * 1e-3
        phase = 2 * math.pi * 0.5 * k * 1e-3
        theta, omega = 0.5 * math.sin(phase), 0.5 * math.pi * math.cos(phase)
        tau = 0.1 * math.sin(phase + 0.3) + rng.gauss(0, 0.002)
        frames: list[tuple[str, tuple[Any, ...], float]] = [
            ("ENC_POS", (round(theta / (2 * math.pi) * 16384), omega, 0), t + rng.gauss(0, 2e-5)),
            ("DRV1_CMD", (0.2 + tau, 1), t + 1.5e-4 + abs(rng.gauss(0, 3e-5))),
            ("DRV2_CMD", (0.2 - tau, 1), t + 1.6e-4 + abs(rng.gauss(0, 3e-5))),
        ]
        if k % 10 == 0:
            frames.append(("DRV1_STATUS", (2, 0, 0.2 + tau, 10 * omega), t + 4e-4))
            frames.append(("DRV2_STATUS", (2, 0, 0.2 - tau, -10 * omega), t + 4.2e-4))
        if k % 100 == 0:
            frames.append(("CTRL_HEARTBEAT", (2,), t + 2e-4))
        for name, values, ts in frames:
            e = enc[name]
            out.append(
                can.Message(
                    timestamp=ts,
                    arbitration_id=e.frame_id,
                    is_extended_id=False,
                    data=e.pack(*values),
                    channel=CHANNEL,
                )
            )
        k += 1
    return out[:n]


# ------------------------------------------------------------------ the other engines

_CDR = struct.Struct(f"<4siII{len(CHANNEL) + 1}s{-(len(CHANNEL) + 1) % 4}xI???B8s")
_FRAME_ID = CHANNEL.encode()


def _cdr(ns: int, msg: can.Message) -> bytes:
    """The CDR of ``/can/bench0/frames`` as McapWriter packs it (checked in :func:`main`)."""
    sec, nsec = divmod(ns, 1_000_000_000)
    return _CDR.pack(
        b"\x00\x01\x00\x00",
        sec,
        nsec,
        len(CHANNEL) + 1,
        _FRAME_ID,
        msg.arbitration_id,
        msg.is_remote_frame,
        msg.is_extended_id,
        msg.is_error_frame,
        msg.dlc,
        msg.data,
    )


def _write_dadhil(
    path: Path, frames: list[can.Message], compression: str, message_index: bool
) -> None:
    with open(path, "wb") as f:
        w = mcaplog.McapFile(f, compression=compression, message_index=message_index)
        sid = w.add_schema(mcaplog.FRAME_SCHEMA_NAME, "ros2msg", mcaplog.FRAME_SCHEMA)
        cid = w.add_channel(mcaplog.frames_topic(CHANNEL), "cdr", sid)
        add, ns_of = w.add_message, mcaplog.ns_from_timestamp
        for msg in frames:
            ns = ns_of(msg.timestamp)
            add(cid, ns, _cdr(ns, msg))
        w.finish()


def _write_fused(path: Path, frames: list[can.Message], compression: str) -> None:
    with open(path, "wb") as f:
        w = mcaplog.McapFile(f, compression=compression)
        sid = w.add_schema(mcaplog.FRAME_SCHEMA_NAME, "ros2msg", mcaplog.FRAME_SCHEMA)
        cid = w.add_channel(mcaplog.frames_topic(CHANNEL), "cdr", sid)
        pack, index, append = mcaplog.frame_record_packer(cid, _FRAME_ID), w.index(cid), w.append
        for msg in frames:
            ns = mcaplog.ns_from_timestamp(msg.timestamp)
            sec, nsec = divmod(ns, 1_000_000_000)
            append(index, ns, pack(ns, sec, nsec, msg))
        w.finish()


def _write_mcap_package(path: Path, frames: list[can.Message], compression: str) -> None:
    from mcap.writer import CompressionType, IndexType, Writer

    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
    with open(path, "wb") as f:
        w = Writer(f, compression=kind, index_types=IndexType.ALL)
        w.start()
        sid = w.register_schema(mcaplog.FRAME_SCHEMA_NAME, "ros2msg", mcaplog.FRAME_SCHEMA)
        cid = w.register_channel(mcaplog.frames_topic(CHANNEL), "cdr", sid)
        add, ns_of = w.add_message, mcaplog.ns_from_timestamp
        for msg in frames:
            ns = ns_of(msg.timestamp)
            add(cid, ns, _cdr(ns, msg), ns)
        w.finish()


def _write_foxglove(
    path: Path, frames: list[can.Message], compression: str, message_index: bool
) -> None:
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()  # not the global one: nothing else logs to this file
    options = MCAPWriteOptions(
        compression=MCAPCompression.Zstd if compression == "zstd" else MCAPCompression.Lz4,
        emit_message_indexes=message_index,
        compression_threads=0,  # one thread, like the others
    )
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx, writer_options=options)
    schema = foxglove.Schema(
        name=mcaplog.FRAME_SCHEMA_NAME, encoding="ros2msg", data=mcaplog.FRAME_SCHEMA
    )
    channel = foxglove.Channel(
        mcaplog.frames_topic(CHANNEL), schema=schema, message_encoding="cdr", context=ctx
    )
    log, ns_of = channel.base.log, mcaplog.ns_from_timestamp
    for msg in frames:
        ns = ns_of(msg.timestamp)
        log(_cdr(ns, msg), ns)
    writer.close()


def _write_logger(path: Path, frames: list[can.Message], **kwargs: Any) -> None:
    with can.Logger(str(path), **kwargs) as writer:
        for msg in frames:
            writer.on_message_received(msg)


def _measure(write: Callable[[Path], None], path: Path, n: int) -> tuple[float, int]:
    """Frames per second of one ``write(path)`` (garbage collector off) and the file size."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        t0 = time.perf_counter()
        write(path)
        dt = time.perf_counter() - t0
    finally:
        if enabled:
            gc.enable()
    return n / dt, path.stat().st_size


def _check_same_cdr(directory: Path, frames: list[can.Message]) -> None:
    """The engines get the very bytes McapWriter writes, or the comparison would be unfair."""
    from mcap.reader import make_reader

    path = directory / "check.mcap"
    some = frames[:50]
    _write_logger(path, some, decode=False)
    with open(path, "rb") as f:
        written = make_reader(f).iter_messages(log_time_order=False)
        for (_, _, message), msg in zip(written, some, strict=True):
            if message.data != _cdr(message.log_time, msg):
                raise SystemExit("bench_record: the engines' CDR differs from McapWriter's")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200_000, help="frames per run")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure (median)")
    parser.add_argument("--dir", type=Path, help="where to write (default: a temporary dir)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    n = args.frames
    frames = traffic(n)
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        d = Path(tmp)
        _check_same_cdr(d, frames)
        try:
            import foxglove  # noqa: F401

            have_foxglove = True
        except ImportError:
            have_foxglove = False
        runs: dict[str, Callable[[Path], None]] = {
            "mcap": lambda p: _write_logger(p, frames, decode=False),
            "blf": lambda p: _write_logger(p, frames),
            "mcap_decode": lambda p: _write_logger(p, frames),
        }
        suffix = {"blf": ".blf"}
        for comp in ("zstd", "lz4"):
            runs[f"dadhil/{comp}"] = lambda p, c=comp: _write_dadhil(p, frames, c, True)
            runs[f"dadhil/{comp}/no_message_index"] = lambda p, c=comp: _write_dadhil(
                p, frames, c, False
            )
            runs[f"dadhil/{comp}/fused"] = lambda p, c=comp: _write_fused(p, frames, c)
            runs[f"mcap/{comp}"] = lambda p, c=comp: _write_mcap_package(p, frames, c)
            if have_foxglove:
                runs[f"foxglove/{comp}"] = lambda p, c=comp: _write_foxglove(p, frames, c, True)
                runs[f"foxglove/{comp}/no_message_index"] = lambda p, c=comp: _write_foxglove(
                    p, frames, c, False
                )
        samples: dict[str, list[tuple[float, int]]] = {k: [] for k in runs}
        for _ in range(args.repeat):
            for key, write in runs.items():
                path = d / ("x" + suffix.get(key, ".mcap"))
                samples[key].append(_measure(write, path, n))
    fig = {k: (statistics.median(f for f, _ in v), v[-1][1]) for k, v in samples.items()}
    out: dict[str, Any] = {
        "frames": n,
        "repeat": args.repeat,
        "mcap_fps": round(fig["mcap"][0]),
        "mcap_bytes": fig["mcap"][1],
        "blf_fps": round(fig["blf"][0]),
        "blf_bytes": fig["blf"][1],
        "mcap_decode_fps": round(fig["mcap_decode"][0]),
        "mcap_decode_bytes": fig["mcap_decode"][1],
        "writer": {
            "engine": "dadhil",
            "compression": "zstd",
            "compression_level": mcaplog.DEFAULT_COMPRESSION_LEVEL,
            "message_index": False,
        },
        "engines": {
            k: {"fps": round(v[0]), "bytes": v[1], "bytes_per_frame": round(v[1] / n, 2)}
            for k, v in fig.items()
            if "/" in k
        },
        "python": platform.python_version(),
        "foxglove_sdk": have_foxglove,
    }
    out["fps_ok"] = out["mcap_fps"] >= FPS_TARGET * out["blf_fps"]
    out["bytes_ok"] = out["mcap_bytes"] <= BYTES_TARGET * out["blf_bytes"]
    blf = out["blf_bytes"]
    print(f"{n} frames, median of {args.repeat} runs")
    print(f"{'writer':34} {'frames/s':>10} {'bytes':>10} {'B/frame':>8} {'x BLF':>6}")
    for key, (fps, size) in fig.items():
        print(f"{key:34} {fps:10.0f} {size:10d} {size / n:8.2f} {size / blf:6.2f}")
    print(
        f"targets: mcap_fps >= blf_fps: {'met' if out['fps_ok'] else 'MISSED'}; "
        f"mcap_bytes <= {BYTES_TARGET} x blf_bytes: {'met' if out['bytes_ok'] else 'MISSED'} "
        f"({out['mcap_bytes'] / blf:.2f} x)"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

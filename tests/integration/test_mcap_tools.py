"""``.mcap`` with python-can's own tools and ``dadhil log``, as processes on a unixcan bus.

python-can's logger, player and logconvert find the ``.mcap`` format through the
entry points; ``kill -9`` of a recording logger loses at most the last 100 ms
of frames and ``log recover`` makes the rest a complete file that the ``mcap``
package's reader (with ``mcap-ros2-support``, not dadhil's code) opens.
The log commands run as ``python -m dadhil log``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from dadhil.bus.mcaplog import McapLogError, ns_from_timestamp
from dadhil.bus.unixcan import ENV_BASE_DIR

pytestmark = pytest.mark.integration

PY = sys.executable
CH = "rec"

# Sends argv[1] frames every argv[2] s on channel argv[3] (never losing one to a slow
# reader), frame k carrying k; prints the send time of each frame as JSON at the end.
SENDER = textwrap.dedent(
    """
    import json, struct, sys, time
    import can
    n, period, channel = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    bus = can.Bus(interface="unixcan", channel=channel, delivery="reliable",
                  preserve_timestamps=True)
    times = []
    t0 = time.monotonic()
    for k in range(n):
        delay = t0 + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        ts = time.time()
        bus.send(can.Message(timestamp=ts, arbitration_id=0x300, is_extended_id=False,
                             data=struct.pack("<Q", k)))
        times.append(ts)
    bus.shutdown()
    json.dump(times, sys.stdout)
    """
)


@pytest.fixture
def base(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private unixcan base directory (0700), also for the subprocesses."""
    path = tmp_path / "u"
    path.mkdir(mode=0o700)
    monkeypatch.setenv(ENV_BASE_DIR, str(path))
    return path


def wait_until(condition: Callable[[], bool], timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def start_logger(base: Path, path: Path) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [PY, "-m", "can.logger", "-i", "unixcan", "-c", CH, "-f", str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    # Its socket is on the channel and the writer has put the MCAP header in the file.
    wait_until(lambda: any((base / CH).glob("*.sock")) and path.exists() and path.stat().st_size)
    return proc


def frames_in(path: Path) -> int:
    """How many frames a file being written has so far (in its complete chunks)."""
    with contextlib.suppress(McapLogError):  # not even the header yet
        return sum(1 for _ in can.LogReader(str(path)))
    return 0


def logtool(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "dadhil", "log", *args], capture_output=True, text=True, timeout=120
    )


def ros2_messages(path: Path) -> Iterator[tuple[str, object, int]]:
    """``(topic, decoded, log_time)`` of the CDR channels, decoded by mcap-ros2-support."""
    factory = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None  # complete and indexed
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "cdr":
                decode = factory.decoder_for("cdr", schema)
                assert decode is not None
                yield channel.topic, decode(message.data), message.log_time


def test_kill_9_loses_at_most_the_last_100_ms(base: Path, tmp_path: Path) -> None:
    path, fixed = tmp_path / "rec.mcap", tmp_path / "fixed.mcap"
    logger = start_logger(base, path)
    sender = subprocess.Popen(
        [PY, "-c", SENDER, "4000", "0.001", CH], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        time.sleep(1.2)
        # How late this host wakes a sleeper just before the kill: a stall delays the
        # logger's timer as much, and is the host's, not the writer's.
        stall, end = 0.0, time.monotonic() + 0.3
        while time.monotonic() < end:
            t = time.monotonic()
            time.sleep(0.001)
            stall = max(stall, time.monotonic() - t - 0.001)
        t_kill = time.time()
        os.kill(logger.pid, signal.SIGKILL)
        logger.wait(timeout=10)
        out, err = sender.communicate(timeout=60)
    finally:
        for proc in (logger, sender):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert sender.returncode == 0, err.decode()
    times = json.loads(out)

    info = logtool("info", str(path))
    assert info.returncode == 2 and info.stdout == ""
    assert info.stderr.count("\n") == 1 and "incomplete MCAP file" in info.stderr

    rec = logtool("recover", str(path), str(fixed))
    assert rec.returncode == 0, rec.stderr
    frames = [(d, t) for topic, d, t in ros2_messages(fixed) if topic == f"/can/{CH}/frames"]
    seqs = [struct.unpack("<Q", bytes(d.data))[0] for d, _ in frames]  # type: ignore[attr-defined]
    kept = len(seqs)
    assert f"kept {kept:,} messages" in rec.stdout
    assert kept > 500, "the logger was killed before it recorded anything: nothing was tested"
    assert seqs == list(range(kept))  # every frame up to the cut, in order
    assert [t for _, t in frames] == [ns_from_timestamp(ts) for ts in times[:kept]]
    if kept < len(times):
        lost_ms = (t_kill - times[kept]) * 1e3
        print(f"kept {kept} frames; first lost sent {lost_ms:.1f} ms before the kill; "
              f"stall {stall * 1e3:.1f} ms")  # fmt: skip
        assert lost_ms <= 100 + stall * 1e3, (
            f"the first lost frame was sent {lost_ms:.1f} ms before the kill "
            f"(host stall just before it: {stall * 1e3:.1f} ms)"
        )


def test_logger_records_and_logtool_reads_it(base: Path, tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    logger = start_logger(base, path)
    t0 = 1_765_000_000.25
    sent = [
        can.Message(timestamp=t0 + k * 1e-3, arbitration_id=0x100 + k % 5, is_extended_id=False,
                    data=bytes([k % 256] * (k % 9)))
        for k in range(200)
    ]  # fmt: skip
    sent.append(can.Message(timestamp=t0 + 1, arbitration_id=0x1ABCDE, data=b"\x01"))
    sent.append(can.Message(timestamp=t0 + 2, arbitration_id=0x7, is_extended_id=False,
                            is_remote_frame=True, dlc=3))  # fmt: skip
    try:
        with can.Bus(
            interface="unixcan", channel=CH, delivery="reliable", preserve_timestamps=True
        ) as bus:
            for msg in sent:
                bus.send(msg)
        # "reliable" means queued for the logger, not read: stop it once every frame
        # is in the file (the writer's timer puts it there within 50 ms)
        wait_until(lambda: frames_in(path) == len(sent))
        logger.send_signal(signal.SIGINT)  # can.logger stops its writer on Ctrl-C
        logger.wait(timeout=30)
    finally:
        if logger.poll() is None:
            logger.kill()
            logger.wait()
    back = list(can.LogReader(str(path)))
    assert len(back) == len(sent)
    for got, msg in zip(back, sent, strict=True):
        assert got.equals(msg, timestamp_delta=None, check_channel=False)
        assert got.timestamp == msg.timestamp and got.channel == CH
    info = logtool("info", str(path))
    assert info.returncode == 0, info.stderr
    assert f"/can/{CH}/frames" in info.stdout and f"{len(sent):>10,}" in info.stdout
    assert "recorder:" in info.stdout and "dadhil.dbc  text/x-dbc" in info.stdout


def test_player_replays_an_mcap_file(base: Path, tmp_path: Path) -> None:
    path = tmp_path / "play.mcap"
    t0 = 1_765_000_000.0
    frames = [
        can.Message(timestamp=t0 + k * 5e-4, arbitration_id=0x200 + k, is_extended_id=k % 7 == 0,
                    is_remote_frame=k % 11 == 0, dlc=k % 9,
                    data=b"" if k % 11 == 0 else bytes(range(k % 9)), channel="x")
        for k in range(100)
    ]  # fmt: skip
    with can.Logger(str(path)) as writer:
        for msg in frames:
            writer(msg)
    got: list[can.Message] = []
    with can.Bus(interface="unixcan", channel=CH) as rx:
        stop = threading.Event()

        def receive() -> None:
            while not stop.is_set():
                msg = rx.recv(0.05)
                if msg is not None:
                    got.append(msg)

        thread = threading.Thread(target=receive)
        thread.start()
        try:
            player = subprocess.run(
                [PY, "-m", "can.player", "-i", "unixcan", "-c", CH,
                 "--bus-kwargs=delivery=reliable", str(path)],  # "=": nargs="+" ends there
                capture_output=True, text=True, timeout=120,
            )  # fmt: skip
            wait_until(lambda: len(got) >= len(frames), timeout=10)
        finally:
            stop.set()
            thread.join()
    assert player.returncode == 0, player.stderr
    key = lambda m: (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data))  # noqa: E731
    assert [key(m) for m in got] == [key(m) for m in frames]


def test_logconvert_both_ways(tmp_path: Path) -> None:
    src, blf, back = tmp_path / "a.mcap", tmp_path / "a.blf", tmp_path / "b.mcap"
    t0 = 1_765_000_000.5
    frames = [
        can.Message(timestamp=t0 + k * 1e-3, arbitration_id=0x123 + k, is_extended_id=k % 2 == 0,
                    data=bytes([k % 256] * 8), channel="bench0")
        for k in range(300)
    ]  # fmt: skip
    with can.Logger(str(src)) as writer:
        for msg in frames:
            writer(msg)
    for a, b in ((src, blf), (blf, back)):
        run = subprocess.run(
            [PY, "-m", "can.logconvert", str(a), str(b)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert run.returncode == 0, run.stderr
    from_blf = list(can.LogReader(str(blf)))
    assert len(from_blf) == len(frames)
    for got, msg in zip(from_blf, frames, strict=True):
        assert got.equals(msg, timestamp_delta=1e-6, check_channel=False)
    again = list(can.LogReader(str(back)))
    assert [m.timestamp for m in again] == [m.timestamp for m in from_blf]  # exact both ways
    assert all(a.equals(b) for a, b in zip(again, from_blf, strict=True))


def test_logtool_refuses_what_is_not_a_whole_mcap_file(tmp_path: Path) -> None:
    good = tmp_path / "good.mcap"
    with can.Logger(str(good)) as writer:
        for k in range(50):
            writer(can.Message(timestamp=1.7e9 + k, arbitration_id=k, data=b"\x00" * 8))
    data = good.read_bytes()
    cases = {
        "truncated": (data[: len(data) // 2], "incomplete MCAP file"),
        "garbage": (bytes(range(256)) * 10, "not an MCAP file"),
        "empty": (b"", "empty file"),
        "text": (b"timestamp,arbitration_id\n1.0,0x100\n", "not an MCAP file"),
        "magic only": (data[:8], "truncated before the end of its header"),
    }
    for name, (content, words) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.mcap"
        path.write_bytes(content)
        run = logtool("info", str(path))
        assert run.returncode == 2 and run.stdout == "", name
        assert run.stderr.startswith("dadhil: error: ") and run.stderr.count("\n") == 1, name
        assert words in run.stderr, (name, run.stderr)
    for args in (["info", str(tmp_path)], ["info", str(tmp_path / "missing.mcap")]):
        run = logtool(*args)
        assert run.returncode == 2 and run.stderr.count("\n") == 1 and "Traceback" not in run.stderr
    run = logtool("recover", str(tmp_path / "garbage.mcap"), str(tmp_path / "out.mcap"))
    assert run.returncode == 2 and "not an MCAP file" in run.stderr
    assert not (tmp_path / "out.mcap").exists() and not list(tmp_path.glob(".out.mcap.*"))
    run = logtool("recover", str(good), str(good))
    assert run.returncode == 2 and "is the input file" in run.stderr
    run = logtool("recover", str(good), str(tmp_path / "no" / "dir.mcap"))
    assert run.returncode == 2 and "does not exist" in run.stderr

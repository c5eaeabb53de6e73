"""``dadhil replay`` as a process onto a private unixcan channel, received by this process.

The log is written with :class:`McapWriter` (frames at 1 ms, frame k carrying
k); what arrives is compared with it frame by frame, and its spacing (the
sender's clock at each send, which unixcan puts in the received timestamp)
with the recording's. The replayer sends with ``delivery=reliable`` so a stall
of this receiver cannot lose a frame, and timing is asserted on medians and
spans, never on a p99: this shared VM stalls processes for milliseconds.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from dadhil.bus.mcaplog import McapWriter
from dadhil.bus.unixcan import ENV_BASE_DIR
from dadhil.protocol.codec import Codec

pytestmark = pytest.mark.integration

PY = sys.executable
N = 300
PERIOD_S = 0.001
T0 = 1_765_000_000.0


@pytest.fixture
def base(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private unixcan base directory (0700), also for the subprocesses."""
    path = tmp_path / "u"
    path.mkdir(mode=0o700)
    monkeypatch.setenv(ENV_BASE_DIR, str(path))
    return path


@pytest.fixture
def channel() -> str:
    return f"rp{uuid.uuid4().hex[:10]}"


def ids_in_turn() -> list[int]:
    codec = Codec.load()
    return [codec.frame_id(n) for n in ("DRV1_CMD", "DRV2_CMD", "ENC_POS", "DRV1_STATUS")]


def write_log(path: Path, channels: tuple[str, ...] = ("bench0",)) -> list[can.Message]:
    ids = ids_in_turn()
    frames = [
        can.Message(
            timestamp=T0 + k * PERIOD_S,
            arbitration_id=ids[k % len(ids)],
            is_extended_id=False,
            data=struct.pack("<Q", k),
            channel=channels[k % len(channels)],
        )
        for k in range(N)
    ]
    writer = McapWriter(str(path), decode=False)
    for msg in frames:
        writer.on_message_received(msg)
    writer.stop()
    return frames


@contextlib.contextmanager
def receiving(base: Path, channel: str) -> Iterator[list[can.Message]]:
    """Frames received on ``channel`` by a thread of this process, until the block ends."""
    got: list[can.Message] = []
    stop = threading.Event()
    bus = can.Bus(interface="unixcan", channel=channel, base_dir=str(base))

    def receive() -> None:
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is not None:
                got.append(msg)

    thread = threading.Thread(target=receive)
    thread.start()
    try:
        yield got
    finally:
        stop.set()
        thread.join()
        bus.shutdown()


def wait_until(condition: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def replay_cmd(path: Path, channel: str, *extra: str) -> list[str]:
    return [PY, "-m", "dadhil.app.replay", str(path), "-i", "unixcan", "-c", channel,
            "--bus-kwargs=delivery=reliable", *extra]  # fmt: skip


def key(msg: can.Message) -> tuple[int, bool, bytes]:
    return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


def test_replay_sends_the_file_with_its_timing(
    base: Path, channel: str, tmp_path: Path, rt
) -> None:
    """Every frame, in order, paced at the recorded rate and never early. How precise
    the pacing is (the 0.1 us p99 of the README) is ``tools/bench_replay.py``'s figure:
    here a slow host's late sends only stretch the bounds by its scale."""
    path, out = tmp_path / "a.mcap", tmp_path / "replay.json"
    frames = write_log(path)
    with receiving(base, channel) as got:
        run = subprocess.run(
            replay_cmd(path, channel, "--json", str(out)),
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        wait_until(lambda: len(got) >= N)
    assert run.returncode == 0, run.stderr
    assert [key(m) for m in got] == [key(m) for m in frames]  # IDs, payloads, order, count
    sent_at = np.array([m.timestamp for m in got])  # the replayer's clock at each send
    # Paced over the recorded span, not sent in a burst: half the frames in its first half
    # (a throttled host sends in bursts of a few ms, which this allows).
    recorded = (N - 1) * PERIOD_S
    first_half = int(np.searchsorted(sent_at - sent_at[0], recorded / 2))
    assert 0.4 * N <= first_half <= 0.6 * N, first_half
    report = json.loads(out.read_text())
    assert report["frames_sent"] == N and report["stopped_by"] is None
    err = report["timing_error_us"]
    # Late or on time, never early; how late is bench_replay's (p50 0.1 us here on a quiet
    # host, ~0.8 ms under a 1-ms-per-5-ms CPU quota: its throttling, not the replayer).
    assert 0 <= err["p50_us"] <= err["p99_us"] <= err["max_us"]
    span = sent_at[-1] - sent_at[0]
    # Never early: the sends keep to deadlines from the schedule's start, so the span is
    # shorter than recorded only by as much as the first frame was late.
    assert recorded - 0.001 - err["max_us"] * 1e-6 <= span <= recorded + 0.1 * rt.scale
    assert f"{N} frames" in run.stdout and "timing error [us]: p50" in run.stdout


def test_exclude_node_and_speed(base: Path, channel: str, tmp_path: Path, rt) -> None:
    path, out = tmp_path / "a.mcap", tmp_path / "replay.json"
    frames = write_log(path)
    codec = Codec.load()
    rig = [m for m in frames if "CTRL" not in codec.message_by_id(m.arbitration_id).senders]
    assert 0 < len(rig) < len(frames)  # or this test checks nothing
    with receiving(base, channel) as got:
        run = subprocess.run(
            replay_cmd(
                path, channel, "--exclude-node", "CTRL", "--speed", "2", "--quiet",
                "--json", str(out),
            ),
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        wait_until(lambda: len(got) >= len(rig))
    assert run.returncode == 0, run.stderr
    assert run.stdout == ""
    assert [key(m) for m in got] == [key(m) for m in rig]
    span = got[-1].timestamp - got[0].timestamp
    recorded = rig[-1].timestamp - rig[0].timestamp
    late_s = json.loads(out.read_text())["timing_error_us"]["max_us"] * 1e-6
    assert recorded / 2 - 0.001 - late_s <= span <= recorded / 2 + 0.1 * rt.scale


def test_sigterm_stops_a_loop_with_the_report(base: Path, channel: str, tmp_path: Path) -> None:
    path, out = tmp_path / "a.mcap", tmp_path / "replay.json"
    frames = write_log(path)
    with receiving(base, channel) as got:
        proc = subprocess.Popen(
            replay_cmd(path, channel, "--loop", "--json", str(out)),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            wait_until(lambda: len(got) >= N + 50, timeout=30)  # into the second pass
            proc.send_signal(signal.SIGTERM)
            stdout, stderr = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        report = json.loads(out.read_text())
        wait_until(lambda: len(got) >= report["frames_sent"])
    assert proc.returncode == 0, stderr
    assert report["stopped_by"] == "SIGTERM" and "stopped by SIGTERM" in stdout
    assert report["frames_sent"] == len(got) >= N + 50 and report["passes"] >= 1
    looped = [key(frames[k % N]) for k in range(len(got))]
    assert [key(m) for m in got] == looped


@pytest.mark.parametrize("kind", ["garbage", "truncated", "missing", "two_channels", "bad_speed"])
def test_bad_input_is_one_line_and_exit_2(
    base: Path, channel: str, tmp_path: Path, kind: str
) -> None:
    path = tmp_path / "a.mcap"
    extra: list[str] = []
    if kind == "garbage":
        path.write_bytes(b"this is not an MCAP file at all\n" * 10)
    elif kind == "truncated":
        write_log(path)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "two_channels":
        write_log(path, ("bench0", "bench1"))
    elif kind == "bad_speed":
        write_log(path)
        extra = ["--speed", "-3"]
    with receiving(base, channel) as got:
        run = subprocess.run(
            replay_cmd(path, channel, *extra), capture_output=True, text=True, timeout=60
        )
    assert run.returncode == 2
    lines = run.stderr.splitlines()
    # "dadhil replay: error:" for a usage error (argparse's), "dadhil: error:" for the rest
    assert len(lines) == 1 and re.match(r"dadhil( replay)?: error: ", lines[0]), run.stderr
    expected = {
        "garbage": "not an MCAP file",
        "truncated": "dadhil log recover",
        "missing": "cannot read",
        "two_channels": "--source-channel",
        "bad_speed": "--speed",
    }[kind]
    assert expected in lines[0]
    assert got == []

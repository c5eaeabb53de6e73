"""The unixcan python-can interface between real processes, in tmp_path base directories."""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import gc
import json
import os
import pty
import re
import resource
import select
import signal
import struct
import subprocess
import sys
import termios
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from dadhil.bus.busload import frame_bits
from dadhil.bus.unixcan import ENV_BASE_DIR, UnixCanBus
from dadhil.errors import BusError

pytestmark = pytest.mark.integration

PY = sys.executable


@pytest.fixture
def base(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A base directory under tmp_path, also exported for subprocesses."""
    path = tmp_path / "u"
    monkeypatch.setenv(ENV_BASE_DIR, str(path))
    return path


@contextlib.contextmanager
def open_bus(base: Path, channel: str = "ch", **kwargs: Any) -> Iterator[UnixCanBus]:
    bus = can.Bus(interface="unixcan", channel=channel, base_dir=str(base), **kwargs)
    assert isinstance(bus, UnixCanBus)
    try:
        yield bus
    finally:
        bus.shutdown()


def sockets(base: Path, channel: str = "ch") -> list[str]:
    return sorted(p.name for p in (base / channel).glob("*.sock"))


def wait_until(condition: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


@contextlib.contextmanager
def fail_if_blocked(seconds: float) -> Iterator[None]:
    """Turn a send that blocks (the bug) into a test failure instead of a hang."""

    def blocked(signum: int, frame: object) -> None:
        raise AssertionError(f"send blocked: the sends did not finish within {seconds} s")

    previous = signal.signal(signal.SIGALRM, blocked)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def std(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)


def test_plugin_is_registered_and_reports_protocol(base: Path) -> None:
    assert "unixcan" in can.VALID_INTERFACES
    with open_bus(base) as classic, open_bus(base, fd=True) as fd:
        assert classic.protocol is can.CanProtocol.CAN_20
        assert fd.protocol is can.CanProtocol.CAN_FD
        assert classic.state is can.BusState.ACTIVE
        assert (base / "ch").stat().st_mode & 0o777 == 0o700
        for name in sockets(base):
            assert (base / "ch" / name).stat().st_mode & 0o777 == 0o600
        assert {"interface": "unixcan", "channel": "ch"} in can.detect_available_configs(
            interfaces=["unixcan"]
        )


FRAMES = [
    std(0x123, b"12345678"),
    std(0x7FF),
    can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01\x02"),
    can.Message(arbitration_id=0x12, is_extended_id=False, is_remote_frame=True, dlc=4),
    can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, is_remote_frame=True, dlc=8),
    can.Message(arbitration_id=0x4, is_extended_id=False, is_error_frame=True, data=bytes(8)),
    can.Message(
        arbitration_id=0x1FFFFFFF,
        is_extended_id=True,
        is_fd=True,
        bitrate_switch=True,
        error_state_indicator=True,
        data=bytes(range(64)),
    ),
    can.Message(arbitration_id=0x181, is_extended_id=False, is_fd=True, data=bytes(range(12))),
]


@pytest.mark.parametrize("sent", FRAMES, ids=lambda m: str(m).split("DL")[0].split("ID:")[1])
def test_frame_kinds_round_trip(base: Path, sent: can.Message) -> None:
    with open_bus(base, fd=True) as tx, open_bus(base, fd=True) as rx:
        before = time.time()
        tx.send(sent)
        got = rx.recv(timeout=2.0)
        assert got is not None
        assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
        assert got.is_rx and got.channel == "ch"
        assert before <= got.timestamp <= time.time()
        assert got.dlc == sent.dlc
        assert rx.recv(timeout=0.05) is None


def test_fd_payload_padded_like_a_controller(base: Path) -> None:
    with open_bus(base, fd=True) as tx, open_bus(base, fd=True) as rx:
        tx.send(can.Message(arbitration_id=1, is_fd=True, data=b"\xaa" * 10))
        got = rx.recv(timeout=2.0)
        assert got is not None and got.is_fd
        assert bytes(got.data) == b"\xaa" * 10 + b"\x00\x00"


def test_invalid_frames_are_refused(base: Path) -> None:
    with open_bus(base) as classic, open_bus(base, "fdch", fd=True) as fd:
        with pytest.raises(can.CanOperationError, match="fd=True"):
            classic.send(can.Message(arbitration_id=1, is_fd=True, data=b"x"))
        with pytest.raises(can.CanOperationError, match="11-bit"):
            classic.send(std(0x800))
        with pytest.raises(can.CanOperationError, match="max 8"):
            classic.send(can.Message(arbitration_id=1, data=bytes(9), check=False))
        with pytest.raises(can.CanOperationError, match="max 64"):
            fd.send(can.Message(arbitration_id=1, is_fd=True, data=bytes(65), check=False))


def test_preserve_timestamps(base: Path) -> None:
    with open_bus(base, preserve_timestamps=True) as tx, open_bus(base) as rx:
        tx.send(can.Message(timestamp=1234.5, arbitration_id=9, data=b"t"))
        got = rx.recv(timeout=2.0)
        assert got is not None and got.timestamp == 1234.5


def test_receive_own_messages(base: Path) -> None:
    with open_bus(base, receive_own_messages=True) as own, open_bus(base) as other:
        own.send(std(0x100, b"own"))
        echo = own.recv(timeout=2.0)
        assert echo is not None and bytes(echo.data) == b"own" and not echo.is_rx
        got = other.recv(timeout=2.0)
        assert got is not None and got.is_rx
        other.send(std(0x200, b"other"))
        assert other.recv(timeout=0.1) is None  # not its own
        got = own.recv(timeout=2.0)
        assert got is not None and got.arbitration_id == 0x200


def test_filters(base: Path) -> None:
    with open_bus(base) as tx, open_bus(base) as rx:
        rx.set_filters([{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
        for arbitration_id in (0x0FF, 0x100, 0x10F, 0x110):
            tx.send(std(arbitration_id))
        tx.send(can.Message(arbitration_id=0x100, is_extended_id=True))
        got = [m.arbitration_id for m in iter(lambda: rx.recv(timeout=0.2), None)]
        assert got == [0x100, 0x10F]


def test_peer_join_and_leave(base: Path) -> None:
    with open_bus(base) as a, open_bus(base) as b:
        a.send(std(1))
        assert b.recv(timeout=2.0) is not None
        with open_bus(base) as c:
            assert len(a.peers) == 2
            a.send(std(2))
            for bus in (b, c):  # the newcomer gets frames sent after it joined
                got = bus.recv(timeout=2.0)
                assert got is not None and got.arbitration_id == 2
            c_socket = os.path.basename(c.path)
            assert c_socket in sockets(base)
        assert c_socket not in sockets(base)  # a leaving peer removes its socket
        a.send(std(3))
        got = b.recv(timeout=2.0)
        assert got is not None and got.arbitration_id == 3
        assert a.peers == [b.path] and a.stats.seq_gaps == 0 and b.stats.seq_gaps == 0


def test_killed_peer_leaves_stale_socket_that_next_sender_removes(base: Path) -> None:
    code = textwrap.dedent(
        """
        import sys, time, can
        bus = can.Bus(interface="unixcan", channel="ch", base_dir=sys.argv[1])
        print(bus.path, flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([PY, "-c", code, str(base)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        victim = proc.stdout.readline().strip()
        with open_bus(base) as a:
            assert victim in a.peers
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
            assert os.path.exists(victim)  # kill -9: no chance to clean up
            a.send(std(0x55))  # no error ...
            assert not os.path.exists(victim)  # ... and the stale socket is gone
            assert victim not in a.peers
    finally:
        proc.kill()
        proc.wait()


def test_unsafe_directories_are_refused(base: Path, tmp_path: Path) -> None:
    base.mkdir(mode=0o700)
    base.chmod(0o777)
    with pytest.raises(can.CanInitializationError, match=f"{base}.*writable by group/others"):
        UnixCanBus("ch", base_dir=base)
    base.chmod(0o700)

    channel_dir = base / "ch"
    channel_dir.mkdir(mode=0o700)
    for mode in (0o770, 0o755, 0o707):
        channel_dir.chmod(mode)
        with pytest.raises(can.CanInitializationError, match=f"{channel_dir}.*must be 0700"):
            UnixCanBus("ch", base_dir=base)
    channel_dir.chmod(0o700)

    not_a_dir = base / "file"
    not_a_dir.write_text("")
    with pytest.raises(BusError, match="not a directory"):  # also a dadhil error
        UnixCanBus("file", base_dir=base)

    if os.getuid() == 0:
        foreign = base / "foreign"
        foreign.mkdir(mode=0o700)
        os.chown(foreign, 65534, 65534)
        with pytest.raises(can.CanInitializationError, match=f"{foreign}.*owned by uid 65534"):
            UnixCanBus("foreign", base_dir=base)

    with UnixCanBus("ch", base_dir=base) as fine:  # repaired: accepted
        assert fine.directory == str(channel_dir)


@pytest.mark.parametrize("channel", ["", "..", ".", "../etc", "a/b", "-x", "a" * 65, "ü", None])
def test_bad_channel_names(base: Path, channel: str | None) -> None:
    with pytest.raises(can.CanInitializationError, match="channel"):
        UnixCanBus(channel, base_dir=base)
    assert not base.exists() or list(base.iterdir()) == []


def test_socket_path_too_long_is_a_clear_error(tmp_path: Path) -> None:
    deep = tmp_path / ("d" * 100)
    with pytest.raises(can.CanInitializationError, match="longer than 107 bytes"):
        UnixCanBus("ch", base_dir=deep)


def queue_capacity() -> int:
    """Datagrams a Unix socket's receive queue takes: the kernel refuses the next
    one only when the queue already holds *more* than ``max_dgram_qlen``."""
    return int(Path("/proc/sys/net/unix/max_dgram_qlen").read_text()) + 1


def test_full_receiver_queue_drops_for_that_peer_only(base: Path) -> None:
    with open_bus(base) as tx, open_bus(base) as stuck, open_bus(base) as reader:
        total = 3 * queue_capacity()
        got = []
        with fail_if_blocked(10.0):
            for seq in range(total):
                start = time.monotonic()
                tx.send(std(0x10, seq.to_bytes(4, "little")))  # timeout None: never waits
                assert time.monotonic() - start < 0.5
                msg = reader.recv(timeout=1.0)
                assert msg is not None
                got.append(int.from_bytes(msg.data, "little"))
        assert got == list(range(total))  # the reading peer lost nothing

        stuck_name = os.path.basename(stuck.path)
        dropped = tx.stats.dropped_by_peer
        assert set(dropped) == {stuck_name} and tx.stats.dropped == dropped[stuck_name]
        accepted = total - dropped[stuck_name]
        assert 1 <= accepted <= queue_capacity()
        kept = [stuck.recv(timeout=1.0) for _ in range(accepted)]
        assert [int.from_bytes(m.data, "little") for m in kept if m] == list(range(accepted))
        assert stuck.recv(timeout=0.05) is None
        assert stuck.stats.seq_gaps == 0

        tx.send(std(0x10, b"next"), timeout=1.0)  # the next frame reveals the loss
        msg = stuck.recv(timeout=1.0)
        assert msg is not None and bytes(msg.data) == b"next"
        assert stuck.stats.seq_gaps == 1
        assert stuck.stats.frames_lost == dropped[stuck_name]
        assert reader.recv(timeout=1.0) is not None and reader.stats.seq_gaps == 0
        assert tx.stats.frames_sent == total + 1

        tx.reset_stats()
        assert tx.stats.dropped == 0 and tx.stats.dropped_by_peer == {}


@pytest.mark.parametrize("value", ["reliable", "Reliable", " drop "])
def test_delivery_option_accepts_strings(base: Path, value: str) -> None:
    # python-can hands config-file and --bus-kwargs values over as strings
    with open_bus(base, delivery=value) as bus:
        assert bus.delivery == value.strip().lower()
    with open_bus(base) as bus:
        assert bus.delivery == "drop"


def test_unknown_delivery_mode_is_one_clear_error(base: Path) -> None:
    with pytest.raises(can.CanInitializationError, match=r"delivery must be one of drop, reliable"):
        UnixCanBus("ch", base_dir=base, delivery="blocking")


def test_reliable_delivery_blocks_then_raises(base: Path) -> None:
    with open_bus(base, delivery="reliable") as tx, open_bus(base) as rx:  # rx never reads
        accepted = 0
        with pytest.raises(can.CanOperationError, match="not delivered") as excinfo:
            for seq in range(100_000):
                start = time.monotonic()
                tx.send(std(0x10, seq.to_bytes(4, "little")), timeout=0.05)
                accepted += 1
        blocked = time.monotonic() - start
        assert isinstance(excinfo.value, BusError)
        assert os.path.basename(rx.path) in str(excinfo.value)
        assert 0.04 <= blocked < 1.0
        assert accepted <= queue_capacity()
        assert tx.stats.dropped_by_peer == {os.path.basename(rx.path): 1}

        start = time.monotonic()
        with pytest.raises(can.CanOperationError):
            tx.send(std(0x10, b"now"), timeout=0)
        assert time.monotonic() - start < 0.05

        received = [rx.recv(timeout=1.0) for _ in range(accepted)]
        assert [int.from_bytes(m.data, "little") for m in received if m] == list(range(accepted))
        assert rx.recv(timeout=0.05) is None
        assert rx.stats.seq_gaps == 0
        tx.send(std(0x10, b"after"), timeout=1.0)  # room again
        got = rx.recv(timeout=1.0)
        assert got is not None and bytes(got.data) == b"after"
        assert rx.stats.seq_gaps == 1  # the undelivered frames are visible to the receiver too
        assert rx.stats.frames_lost == 2 == tx.stats.dropped


def test_reliable_send_resumes_when_receiver_reads(base: Path) -> None:
    with open_bus(base, delivery="reliable") as tx, open_bus(base) as rx:
        total = 200

        result: list[int] = []

        def reader() -> None:
            while len(result) < total and (msg := rx.recv(timeout=5.0)) is not None:
                result.append(msg.data[0])
                time.sleep(0.0005)  # slower than the sender

        thread = threading.Thread(target=reader)
        thread.start()
        for i in range(total):
            tx.send(std(0x20, bytes([i % 256])))  # timeout None: waits for the reader
        thread.join(timeout=10)
        assert result == [i % 256 for i in range(total)]
        assert tx.stats.dropped == 0 and rx.stats.seq_gaps == 0


MUTE_PEER = textwrap.dedent(
    """
    import os, socket, sys
    # a socket in the channel directory that nobody reads until told
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = os.path.join(sys.argv[1], f"{os.getpid()}-mute.sock")
    sock.bind(path)
    print(path, flush=True)
    sys.stdin.readline()
    held = 0
    while True:
        try:
            sock.recv(200, socket.MSG_DONTWAIT)
        except BlockingIOError:
            break
        held += 1
    os.unlink(path)
    print(held, flush=True)
    """
)

_LOGGED = re.compile(rb"ID:\s+010\s.*?DL:\s+4\s+((?:[0-9a-f]{2} ){3}[0-9a-f]{2})")


def logged_seqs(out: bytes) -> list[int]:
    """The sequence numbers (4-byte payloads of ID 0x10) in ``can.logger`` output."""
    return [int.from_bytes(bytes.fromhex(m.decode()), "little") for m in _LOGGED.findall(out)]


def read_logged(stream: int, out: bytes, count: int, timeout: float = 10.0) -> bytes:
    """``out`` and what follows on ``stream`` until ``count`` frames are logged in all."""
    deadline = time.monotonic() + timeout
    while len(logged_seqs(out)) < count:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError(f"{count} frames not logged: {out[-2000:]!r}")
        readable, _, _ = select.select([stream], [], [], min(remaining, 0.1))
        if readable:
            chunk = os.read(stream, 65536)
            if not chunk:
                raise AssertionError(f"output ended before {count} frames: {out[-2000:]!r}")
            out += chunk
    return out


@contextlib.contextmanager
def cpu_wait_clock() -> Iterator[Callable[[], float]]:
    """Seconds this thread has spent runnable but waiting for a CPU (the host's
    stalls), from ``/proc/thread-self/schedstat``; always 0.0 where the kernel
    does not keep it. Sleeping (a blocked send) is not counted."""
    try:
        fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
    except OSError:
        yield lambda: 0.0
        return
    try:
        yield lambda: int(os.pread(fd, 100, 0).split()[1]) * 1e-9
    finally:
        os.close(fd)


def test_peers_that_stop_reading_never_slow_a_sender(base: Path) -> None:
    """A mute socket and a SIGSTOPped can.logger lose frames; the sender never waits."""
    channel, warmup, count = "slow", 5, 2000
    chdir = base / channel
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs: list[subprocess.Popen[Any]] = []
    try:
        logger = subprocess.Popen(
            [PY, "-m", "can.logger", "-i", "unixcan", "-c", channel],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=env,
        )
        procs.append(logger)
        wait_until(lambda: chdir.is_dir() and sockets(base, channel) != [], timeout=20)
        [logger_name] = sockets(base, channel)
        mute = subprocess.Popen(
            [PY, "-c", MUTE_PEER, str(chdir)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        procs.append(mute)
        assert mute.stdout is not None and mute.stdin is not None and logger.stdout is not None
        mute_name = os.path.basename(mute.stdout.readline().strip())

        # The reading peer reads after every send, in this process, so it keeps up
        # however loaded the host is (a reader process starved for more than a
        # queue's worth of frames loses frames, as it should).
        with open_bus(base, channel) as tx, open_bus(base, channel) as reader:
            seen: list[int] = []

            def read() -> None:
                while (got := reader.recv(timeout=0)) is not None:
                    seen.append(int.from_bytes(got.data, "little"))

            wait_until(lambda: len(tx.peers) == 3)
            frames = [std(0x10, seq.to_bytes(4, "little")) for seq in range(warmup + count + 1)]
            for msg in frames[:warmup]:
                tx.send(msg)
                read()
                time.sleep(0.001)
            out = read_logged(logger.stdout.fileno(), b"", warmup)
            logger.send_signal(signal.SIGSTOP)  # Ctrl-Z
            stat_file = Path(f"/proc/{logger.pid}/stat")
            wait_until(lambda: stat_file.read_text().rsplit(")", 1)[1].split()[0] == "T")

            durations, stalls, sleeps = [], [], 0
            # No other thread that could take the GIL from a send. An earlier test's Dask
            # client leaves its offload executor's idle thread behind (it waits on a queue).
            others = [
                t.name
                for t in threading.enumerate()
                if t is not threading.main_thread() and not t.name.startswith("Dask-Offload")
            ]
            assert not others, f"a send could wait for another thread's GIL: {others}"
            gc.disable()  # the collector would be this process's pause, not the bus's
            try:
                with fail_if_blocked(30.0), cpu_wait_clock() as cpu_wait:
                    next_slot = time.perf_counter()
                    for msg in frames[warmup : warmup + count]:
                        next_slot += 0.001  # 1 kHz, the controller's rate
                        before = resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw
                        w0 = cpu_wait()
                        t0 = time.perf_counter()
                        tx.send(msg)  # timeout None, as the controller sends
                        t1 = time.perf_counter()
                        stalls.append(cpu_wait() - w0)
                        durations.append(t1 - t0)
                        sleeps += resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw - before
                        read()
                        time.sleep(max(0.0, next_slot - time.perf_counter()))
            finally:
                gc.enable()
            during = tx.stats.dropped_by_peer

            logger.send_signal(signal.SIGCONT)
            kept = count - during[logger_name]  # what the stopped logger's queue held
            out = read_logged(logger.stdout.fileno(), out, warmup + kept)
            tx.send(frames[-1])  # the next frame reveals the loss to the logger
            out = read_logged(logger.stdout.fileno(), out, warmup + kept + 1)
            read()
            total, dropped = tx.stats.frames_sent, tx.stats.dropped_by_peer
            reader_stats = reader.stats

            mute.stdin.write("stop\n")
            mute.stdin.flush()
            mute_held = int(mute.stdout.readline())
    finally:
        for proc in procs:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGCONT)
            proc.kill()
            proc.wait()

    # The sender never waited. A send takes ~20-50 us here; the bug blocked it for
    # seconds, or forever. A blocked send sleeps (a voluntary context switch):
    # there must be none. The times are perf_counter around each send less the
    # time the thread was runnable but had no CPU (/proc schedstat): this shared
    # 2-core VM takes the CPU away for 3-10 ms at any instant, often while a
    # neighbour runs an emulator, and that is the host's stall, not the bus's. The
    # hypervisor's own steal is not in schedstat: it once put 3 ms into two sends of
    # 2000, so the 1 ms bound is on the 99th percentile (20 sends), and the max gets
    # 20 ms; a failure also shows the raw wall-clock figures.
    own = sorted(d - s for d, s in zip(durations, stalls, strict=True))
    wall = sorted(durations)
    p99 = int(len(own) * 0.99) - 1
    seen_as = f"(wall clock: p99 {wall[p99] * 1e6:.0f} us, max {wall[-1] * 1e6:.0f} us)"
    assert sleeps == 0, f"send slept {sleeps} times {seen_as}"
    assert own[p99] < 1e-3, f"99th percentile of send: {own[p99] * 1e6:.0f} us {seen_as}"
    assert own[-1] < 20e-3, f"slowest send: {own[-1] * 1e6:.0f} us {seen_as}"

    # Drops are counted per peer at the sender, and only for the peers that stopped.
    assert total == warmup + count + 1
    assert set(dropped) == {logger_name, mute_name}, dropped
    assert dropped[mute_name] == total - mute_held and 1 <= mute_held <= queue_capacity()
    assert dropped[logger_name] == during[logger_name] == count - kept
    assert 1 <= kept <= queue_capacity()  # or this test checks nothing
    assert tx.stats.dropped == sum(dropped.values())

    # The logger printed what its queue held, then saw the gap (one warning line).
    assert logged_seqs(out) == [*range(warmup + kept), warmup + count]
    gap = re.search(rb"sequence gap from sender [0-9a-f]{8}: .*?, (\d+) frames lost", out)
    assert gap is not None and int(gap.group(1)) == dropped[logger_name]

    # The reading peer lost nothing meanwhile.
    assert seen == list(range(total))
    assert reader_stats.seq_gaps == 0 and reader_stats.frames_lost == 0


def test_fileno_with_select_notifier_and_asyncio(base: Path) -> None:
    with open_bus(base) as tx, open_bus(base) as rx:
        assert select.select([rx.fileno()], [], [], 0) == ([], [], [])
        tx.send(std(0x1))
        readable, _, _ = select.select([rx.fileno()], [], [], 2.0)
        assert readable == [rx.fileno()]
        assert rx.recv(timeout=0) is not None

        reader = can.BufferedReader()
        notifier = can.Notifier(rx, [reader], timeout=0.1)
        try:
            tx.send(std(0x2))
            got = reader.get_message(timeout=2.0)
            assert got is not None and got.arbitration_id == 0x2
        finally:
            notifier.stop()

        async def via_event_loop() -> can.Message:
            async_reader = can.AsyncBufferedReader()
            loop = asyncio.get_running_loop()
            loop_notifier = can.Notifier(rx, [async_reader], timeout=0.1, loop=loop)
            try:
                tx.send(std(0x3))
                return await asyncio.wait_for(async_reader.get_message(), 2.0)
            finally:
                loop_notifier.stop()

        assert asyncio.run(via_event_loop()).arbitration_id == 0x3


def test_shutdown_wakes_a_blocked_receiver_and_removes_socket(base: Path) -> None:
    bus = UnixCanBus("ch", base_dir=base)
    outcome: list[BaseException] = []

    def forever() -> None:
        try:
            bus.recv(timeout=None)
        except can.CanOperationError as exc:
            outcome.append(exc)

    thread = threading.Thread(target=forever)
    thread.start()
    time.sleep(0.1)
    bus.shutdown()
    thread.join(timeout=5)
    assert not thread.is_alive() and len(outcome) == 1
    assert not os.path.exists(bus.path)
    bus.shutdown()  # idempotent
    with pytest.raises(can.CanOperationError, match="shut down"):
        bus.send(std(1))


def test_bus_load_statistics(base: Path) -> None:
    with open_bus(base, bitrate=500_000) as tx, open_bus(base, bitrate=500_000) as rx:
        for _ in range(10):
            tx.send(std(0x181, bytes(8)))
        for _ in range(10):
            assert rx.recv(timeout=2.0) is not None
        sent, seen = tx.stats, rx.stats
        assert sent.frames_sent == 10 and sent.bits_sent == 10 * 135
        assert seen.frames_received == 10 and seen.bits_received == 10 * 135
        assert sent.busy_s == pytest.approx(10 * 135 / 500_000)
        assert tx.bus_load(1.0) == pytest.approx(10 * 135 / 500_000)
        assert 0 < sent.bus_load == pytest.approx(sent.busy_s / sent.elapsed_s, rel=0.5)
        tx.reset_stats()
        assert tx.stats.frames_sent == 0 and tx.stats.busy_s == 0.0

    with open_bus(base, fd=True, bitrate=1_000_000, data_bitrate=5_000_000) as tx:
        tx.send(can.Message(arbitration_id=1, is_fd=True, bitrate_switch=True, data=bytes(64)))
        expected = frame_bits(64, extended=True, fd=True, bitrate_switch=True)
        assert tx.stats.bits_sent == expected.total
        assert tx.stats.busy_s == pytest.approx(expected.duration(1e6, 5e6))


STRESS_CHILD = textwrap.dedent(
    """
    import json, struct, sys, threading, time
    import can

    index, nprocs, count, base = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    scale = float(sys.argv[5])  # the host's: a slow host gets longer to read and to wait
    # reliable: a sender waits for a reader thread that falls behind
    bus = can.Bus(interface="unixcan", channel="stress", base_dir=base, delivery="reliable")
    print("ready", flush=True)
    sys.stdin.readline()  # go: every peer is bound
    expected = {i: 0 for i in range(nprocs) if i != index}
    errors = []

    def reader():
        remaining = count * (nprocs - 1)
        deadline = time.monotonic() + 55 * scale
        while remaining and time.monotonic() < deadline:
            msg = bus.recv(timeout=1.0)
            if msg is None:
                continue
            sender, seq = struct.unpack("<II", msg.data)
            if msg.arbitration_id != 0x100 + sender or seq != expected[sender]:
                errors.append([sender, seq, expected[sender]])
                expected[sender] = seq
            expected[sender] += 1
            remaining -= 1

    thread = threading.Thread(target=reader)
    thread.start()
    for seq in range(count):
        msg = can.Message(arbitration_id=0x100 + index, is_extended_id=False,
                          data=struct.pack("<II", index, seq))
        bus.send(msg, timeout=10.0 * scale)
    thread.join()
    print(json.dumps({"index": index, "received": expected, "errors": errors[:10],
                      "seq_gaps": bus.stats.seq_gaps}), flush=True)
    sys.stdin.readline()  # exit: every peer is done
    bus.shutdown()
    """
)


def test_three_processes_100k_frames_each_none_lost_in_order(base: Path, rt) -> None:
    """Three processes send to each other reliably: every frame arrives, in order. On a
    slow host fewer frames (the three share its CPU: a quarter at twice the scale), still
    thousands of times the receive queue's 11, and longer waits."""
    nprocs, count = 3, int(100_000 / rt.scale**2)
    procs = [
        subprocess.Popen(
            [PY, "-c", STRESS_CHILD, str(i), str(nprocs), str(count), str(base), str(rt.scale)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        for i in range(nprocs)
    ]

    def kill_all() -> None:
        for proc in procs:
            proc.kill()

    watchdog = threading.Timer(80 * rt.scale, kill_all)
    watchdog.start()
    try:
        for proc in procs:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        start = time.monotonic()
        for proc in procs:
            assert proc.stdin is not None
            proc.stdin.write("go\n")
            proc.stdin.flush()
        reports = [json.loads(proc.stdout.readline()) for proc in procs]  # type: ignore[union-attr]
        elapsed = time.monotonic() - start
        for proc in procs:
            proc.stdin.write("exit\n")  # type: ignore[union-attr]
            proc.stdin.flush()  # type: ignore[union-attr]
        for proc in procs:
            assert proc.wait(timeout=10) == 0
    finally:
        watchdog.cancel()
        for proc in procs:
            proc.kill()
            proc.wait()
    for report in reports:
        others = {str(i) for i in range(nprocs)} - {str(report["index"])}
        assert report["errors"] == []
        assert report["received"] == dict.fromkeys(others, count)
        assert report["seq_gaps"] == 0
    assert elapsed < 60 * rt.scale
    assert sockets(base, "stress") == []


def _read_until(stream: int, pattern: re.Pattern[bytes], timeout: float) -> bytes:
    out = b""
    deadline = time.monotonic() + timeout
    while not pattern.search(out):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError(f"{pattern.pattern!r} not seen in output: {out[-2000:]!r}")
        readable, _, _ = select.select([stream], [], [], min(remaining, 0.1))
        if readable:
            chunk = os.read(stream, 65536)
            if not chunk:
                raise AssertionError(f"output ended before {pattern.pattern!r}: {out[-2000:]!r}")
            out += chunk
    return out


def test_can_logger_prints_frames_from_another_process(base: Path) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    logger = subprocess.Popen(
        [PY, "-m", "can.logger", "-i", "unixcan", "-c", "logch"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        wait_until(lambda: sockets(base, "logch") != [], timeout=20)
        sender = textwrap.dedent(
            """
            import can
            with can.Bus(interface="unixcan", channel="logch") as bus:
                bus.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"hello"))
                bus.send(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\\x2a"))
            """
        )
        subprocess.run([PY, "-c", sender], check=True, env=env, timeout=30)
        assert logger.stdout is not None
        out = _read_until(logger.stdout.fileno(), re.compile(rb"ID:\s+001abcde.*?2a"), 10)
        assert re.search(rb"ID:\s+123 .*?68 65 6c 6c 6f", out)
        logger.send_signal(signal.SIGINT)
        logger.wait(timeout=10)
        assert sockets(base, "logch") == []
    finally:
        logger.kill()
        logger.wait()


DBC = """VERSION ""

NS_ :

BS_:

BU_: ENC

BO_ 385 ENC_POS: 8 ENC
 SG_ position : 0|32@1- (1,0) [-2147483648|2147483647] "counts" Vector__XXX
"""


def test_cantools_monitor_shows_frames(base: Path, tmp_path: Path) -> None:
    cantools = Path(PY).parent / "cantools"
    if not cantools.exists():
        pytest.skip("cantools command not installed")
    dbc = tmp_path / "t.dbc"
    dbc.write_text(DBC)
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    monitor = subprocess.Popen(
        [str(cantools), "monitor", "-i", "unixcan", "-c", "mon", str(dbc)],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=dict(os.environ, TERM="xterm"),
        start_new_session=True,
    )
    os.close(slave)
    try:
        wait_until(lambda: sockets(base, "mon") != [], timeout=20)
        with open_bus(base, "mon") as bus:
            bus.send(std(385, (-123456).to_bytes(4, "little", signed=True) + bytes(4)))
            _read_until(master, re.compile(rb"ENC_POS.*?-123456", re.S), 10)
        os.write(master, b"q")
        assert monitor.wait(timeout=10) == 0
        assert sockets(base, "mon") == []  # removed at exit even without shutdown()
    finally:
        monitor.kill()
        monitor.wait()
        os.close(master)

"""dadhil.bus.port: the hot-path frame ports of unixcan and of any python-can bus (virtual).

Two buses on a temporary unixcan channel (or python-can's ``virtual`` channel), each
checked against python-can's own API on the same bus as the oracle: what ``bus.recv``
returns, ``BusABC._matches_filters`` for the filters. SocketCAN's port runs in the VM
lane (tests/vm/test_socketcan_port_vm.py).
"""

from __future__ import annotations

import contextlib
import resource
import socket
import struct
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dadhil.bus.port import (
    EXTENDED,
    BusFilter,
    FramePortError,
    GenericPort,
    frame_port,
)
from dadhil.bus.unixcan import UnixCanBus, UnixCanOperationError, UnixCanPort
from dadhil.bus.unixchannel import RESCAN_S


@contextlib.contextmanager
def unixcan(tmp_path: Path, n: int = 2, **kwargs: Any) -> Iterator[list[UnixCanBus]]:
    buses = [UnixCanBus("ch", base_dir=tmp_path / "u", **kwargs) for _ in range(n)]
    try:
        yield buses
    finally:
        for bus in buses:
            bus.shutdown()


@contextlib.contextmanager
def virtual(n: int = 2, **kwargs: Any) -> Iterator[list[can.BusABC]]:
    channel = f"port-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel, **kwargs) for _ in range(n)]
    try:
        yield buses
    finally:
        for bus in buses:
            bus.shutdown()


def std(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)


def voluntary_switches() -> int:
    """This thread's voluntary context switches: each time it blocked in the kernel."""
    return resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw


# --------------------------------------------------------------- dispatch


def test_frame_port_is_the_buss_own_or_the_generic_adapter(tmp_path: Path) -> None:
    with unixcan(tmp_path, 1) as (u,), virtual(1) as (v,):
        assert isinstance(frame_port(u), UnixCanPort)
        assert isinstance(frame_port(v), GenericPort)


# --------------------------------------------------------------- frames, both ports

KINDS = [
    std(0x101, b"\x01\x02\x03\x04\x05\x06\x07\x08"),
    std(0x7FF),
    std(0x000, b"\x00"),
    can.Message(arbitration_id=0x101, is_extended_id=True, data=b"ext"),
    can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=bytes(8)),
]
SKIPPED = [
    can.Message(arbitration_id=0x12, is_extended_id=False, is_remote_frame=True, dlc=4),
    can.Message(arbitration_id=0x4, is_extended_id=False, is_error_frame=True, data=bytes(8)),
]


def expected(msg: can.Message) -> tuple[int, bytes]:
    ident = msg.arbitration_id | (EXTENDED if msg.is_extended_id else 0)
    return ident, bytes(msg.data)


@pytest.mark.parametrize("kind", ["unixcan", "virtual"])
def test_port_receives_what_recv_would_and_skips_remote_and_error_frames(
    tmp_path: Path, kind: str
) -> None:
    """A third bus on the channel receives with bus.recv: the oracle for each frame,
    its timestamp included."""
    opened = unixcan(tmp_path, 3) if kind == "unixcan" else virtual(3)
    with opened as (tx, rx, oracle):
        port = frame_port(rx)
        for msg in [*SKIPPED, *KINDS, *SKIPPED]:
            tx.send(msg)
        got = [port.recv_frame(2.0) for _ in KINDS]
        assert port.recv_frame(0.05) is None  # the trailing remote and error frames: skipped
        seen = [oracle.recv(2.0) for _ in range(len(KINDS) + 2 * len(SKIPPED))]
        assert all(m is not None for m in seen)  # python-can's recv returns all of them
        data_frames = [m for m in seen if m and not (m.is_remote_frame or m.is_error_frame)]
        for frame, msg, sent in zip(got, data_frames, KINDS, strict=True):
            assert frame is not None
            ident, data, timestamp = frame
            assert (ident, data) == expected(sent)
            assert type(data) is bytes
            assert timestamp == msg.timestamp  # what recv's msg.timestamp is on this bus
            assert abs(timestamp - time.time()) < 5.0


def test_extended_id_never_aliases_a_standard_one(tmp_path: Path) -> None:
    with unixcan(tmp_path) as (tx, rx):
        port = frame_port(rx)
        tx.send(can.Message(arbitration_id=0x101, is_extended_id=True, data=b"e"))
        tx.send(std(0x101, b"s"))
        first, second = port.recv_frame(2.0), port.recv_frame(2.0)
        assert first is not None and second is not None
        assert (first[0], second[0]) == (0x101 | EXTENDED, 0x101)


def test_fd_data_frames_come_as_data_frames(tmp_path: Path) -> None:
    with unixcan(tmp_path, fd=True) as (tx, rx):
        port = frame_port(rx)
        tx.send(
            can.Message(
                arbitration_id=0x181, is_extended_id=False, is_fd=True, data=bytes(range(12))
            )
        )
        frame = port.recv_frame(2.0)
        assert frame is not None and frame[:2] == (0x181, bytes(range(12)))


@pytest.mark.parametrize("kind", ["unixcan", "virtual"])
def test_send_frame_is_received_by_python_can_recv(tmp_path: Path, kind: str) -> None:
    opened = unixcan(tmp_path) if kind == "unixcan" else virtual()
    with opened as (tx, rx):
        port = frame_port(tx)
        before = time.time()
        port.send_frame(0x101, b"\x10\x20\x30")
        port.send_frame(0x7FF, b"")
        port.send_frame(0x0, bytearray(8))  # any bytes-like
        got = [rx.recv(2.0) for _ in range(3)]
        assert [(m.arbitration_id, bytes(m.data)) for m in got if m] == [
            (0x101, b"\x10\x20\x30"),
            (0x7FF, b""),
            (0x0, bytes(8)),
        ]
        for msg in got:
            assert msg is not None and not msg.is_extended_id and not msg.is_remote_frame
            assert before <= msg.timestamp <= time.time()
        assert rx.recv(0.05) is None


@pytest.mark.parametrize("kind", ["unixcan", "virtual"])
def test_send_frame_refuses_what_is_not_a_classic_standard_frame(tmp_path: Path, kind: str) -> None:
    opened = unixcan(tmp_path) if kind == "unixcan" else virtual()
    with opened as (tx, rx):
        port = frame_port(tx)
        for ident, data in ((0x800, b""), (-1, b""), (0x100, bytes(9))):
            with pytest.raises(can.CanError):
                port.send_frame(ident, data)
        assert rx.recv(0.05) is None  # nothing went out


def test_generic_refusal_is_a_dadhil_bus_error() -> None:
    from dadhil.errors import BusError

    with virtual(1) as (bus,):
        with pytest.raises(FramePortError) as info:
            frame_port(bus).send_frame(0x800, b"")
        assert isinstance(info.value, BusError) and isinstance(info.value, can.CanOperationError)


def test_unixcan_port_and_api_share_sequence_and_statistics(tmp_path: Path) -> None:
    with unixcan(tmp_path) as (tx, rx):
        tx_port, rx_port = frame_port(tx), frame_port(rx)
        for k in range(6):
            if k % 2:
                tx_port.send_frame(0x100 + k, bytes([k]))
            else:
                tx.send(std(0x100 + k, bytes([k])))
        for k in range(6):
            if k % 2:
                frame = rx_port.recv_frame(2.0)
                assert frame is not None and frame[0] == 0x100 + k
            else:
                msg = rx.recv(2.0)
                assert msg is not None and msg.arbitration_id == 0x100 + k
        assert tx.stats.frames_sent == 6 and tx.stats.bits_sent > 0
        assert rx.stats.frames_received == 6 and rx.stats.bits_received == tx.stats.bits_sent
        assert rx.stats.seq_gaps == 0  # one sequence for both paths


def test_unixcan_reliable_send_frame_raises_for_a_full_peer(tmp_path: Path) -> None:
    with unixcan(tmp_path, delivery="reliable") as (tx, rx):
        port = frame_port(tx)
        with pytest.raises(UnixCanOperationError, match="not delivered"):
            for _ in range(10_000):  # the queue holds ~11 datagrams
                port.send_frame(0x100, b"x", timeout=0)
        assert tx.stats.dropped >= 1 and rx.stats.frames_received == 0


# --------------------------------------------------------------- filters


def test_unixcan_port_follows_filters_set_at_open_and_later(tmp_path: Path) -> None:
    base = tmp_path / "u"
    exact = [{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}]
    with (
        UnixCanBus("ch", base_dir=base) as tx,
        UnixCanBus("ch", base_dir=base, can_filters=exact) as rx,
    ):
        port = frame_port(rx)

        def received() -> list[int]:
            for ident in (0x100, 0x101, 0x10F):
                tx.send(std(ident))
            tx.send(can.Message(arbitration_id=0x101, is_extended_id=True))
            out = []
            while (frame := port.recv_frame(0.05)) is not None:
                out.append(frame[0])
            return out

        assert received() == [0x101]  # at open; the extended 0x101 is another frame
        rx.set_filters([{"can_id": 0x100, "can_mask": 0x7F0}])  # no "extended": both kinds
        assert received() == [0x100, 0x101, 0x10F, 0x101 | EXTENDED]
        rx.set_filters(None)
        assert received() == [0x100, 0x101, 0x10F, 0x101 | EXTENDED]


def test_generic_port_follows_the_buss_filters() -> None:
    with virtual() as (tx, rx):
        rx.set_filters([{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
        port = frame_port(rx)
        for ident in (0x180, 0x181, 0x182):
            tx.send(std(ident))
        frame = port.recv_frame(2.0)
        assert frame is not None and frame[0] == 0x181
        assert port.recv_frame(0.05) is None


class _Filtered(can.BusABC):
    """A bus with nothing but python-can's filter state: BusFilter's oracle."""

    def __init__(self) -> None:
        super().__init__(channel=None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise NotImplementedError


FILTER = st.fixed_dictionaries(
    {"can_id": st.integers(0, 0x1FFFFFFF), "can_mask": st.integers(0, 0xFFFFFFFF)},
    optional={"extended": st.booleans()},
)
EXACT = st.builds(
    lambda i, e: {
        "can_id": i & (0x1FFFFFFF if e else 0x7FF),
        "can_mask": 0xFFFFFFFF,
        "extended": e,
    },
    st.integers(0, 0x1FFFFFFF),
    st.booleans(),
)
FRAME_ID = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.just(False)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.just(True)),
)


@settings(max_examples=300, deadline=None)
@given(
    filters=st.one_of(st.lists(FILTER, max_size=4), st.lists(EXACT, max_size=4)),
    frames=st.lists(FRAME_ID, min_size=1, max_size=8),
)
def test_bus_filter_passes_what_python_can_matches(
    filters: list[dict[str, Any]], frames: list[tuple[int, bool]]
) -> None:
    bus = _Filtered()
    bus.set_filters(filters)  # type: ignore[arg-type]
    test = BusFilter(bus)
    for arbitration_id, extended in frames:
        msg = can.Message(arbitration_id=arbitration_id, is_extended_id=extended)
        ident = arbitration_id | (EXTENDED if extended else 0)
        assert test.passes(ident) is bus._matches_filters(msg), (filters, hex(ident))


def test_bus_filter_uses_a_set_for_exact_filters_and_follows_set_filters() -> None:
    bus = _Filtered()
    test = BusFilter(bus)
    assert test.passes(0x123)  # no filters: everything
    bus.set_filters([{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
    assert test.passes(0x181) and not test.passes(0x182)
    assert test._exact == frozenset({0x181})
    bus.set_filters([{"can_id": 0x180, "can_mask": 0x7F0, "extended": False}])
    assert test.passes(0x182) and not test.passes(0x182 | EXTENDED) and test._exact is None


# --------------------------------------------------------------- bad datagrams


def test_unixcan_port_skips_and_counts_bad_datagrams(tmp_path: Path) -> None:
    """Whatever lands on the socket, recv_frame raises nothing: a bad datagram is counted
    as malformed (as bus.recv counts it) and the next good frame comes through."""
    with unixcan(tmp_path) as (tx, rx):
        port = frame_port(rx)
        good = struct.Struct("=2sBBIQdIBBBB")
        bad = [
            b"",
            b"x",
            bytes(39),
            bytes(41),
            bytes(200),
            b"XX" + bytes(38),  # wrong magic
            good.pack(b"uC", 9, 0, 1, 1, 0.0, 0x100, 0, 0, 0, 0) + bytes(8),  # wrong version
            good.pack(b"uC", 1, 0, 1, 1, 0.0, 0x100, 9, 0, 0, 0) + bytes(8),  # length 9
            good.pack(b"uC", 1, 0, 1, 2, 0.0, 0x100, 65, 0, 0, 0) + bytes(64),  # FD length 65
        ]
        out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            for datagram in bad:
                out.sendto(datagram, rx.path)
            tx.send(std(0x181, b"ok"))
            frame = port.recv_frame(2.0)
        finally:
            out.close()
        assert frame is not None and frame[:2] == (0x181, b"ok")
        assert rx.stats.malformed == len(bad)
        assert port.recv_frame(0.0) is None


@settings(max_examples=200, deadline=None)
@given(datagram=st.binary(max_size=120))
def test_unixcan_port_never_raises_for_any_datagram(datagram: bytes) -> None:
    with (
        contextlib.ExitStack() as stack,
        socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as out,
    ):
        base = Path(stack.enter_context(_tmpdir()))
        rx = stack.enter_context(UnixCanBus("ch", base_dir=base))
        port = frame_port(rx)
        out.sendto(datagram, rx.path)
        frame = port.recv_frame(0)  # a datagram is queued by the time sendto returns
        if frame is not None:  # a datagram that happens to be a valid frame
            ident, data, _ = frame
            assert 0 <= ident & ~EXTENDED <= 0x1FFFFFFF and len(data) <= 64


@contextlib.contextmanager
def _tmpdir() -> Iterator[str]:
    import tempfile

    with tempfile.TemporaryDirectory(prefix="port-") as path:
        yield path


# --------------------------------------------------------------- timeouts and spin_from


@pytest.mark.parametrize("kind", ["unixcan", "virtual"])
def test_timeouts(tmp_path: Path, kind: str) -> None:
    opened = unixcan(tmp_path) if kind == "unixcan" else virtual()
    with opened as (tx, rx):
        port = frame_port(rx)
        t0 = time.perf_counter()
        assert port.recv_frame(0) is None
        assert port.recv_frame(0.05) is None
        assert time.perf_counter() - t0 >= 0.05
        # None: waits as long as it takes
        threading.Timer(0.1, lambda: tx.send(std(0x42, b"late"))).start()
        frame = port.recv_frame(None)
        assert frame is not None and frame[:2] == (0x42, b"late")


@pytest.mark.parametrize("kind", ["unixcan", "virtual"])
def test_frame_during_the_blocking_part_and_during_the_spin(tmp_path: Path, kind: str) -> None:
    opened = unixcan(tmp_path) if kind == "unixcan" else virtual()
    with opened as (tx, rx):
        port = frame_port(rx)
        # sent before spin_from: the kernel wakes the wait
        threading.Timer(0.05, lambda: tx.send(std(1, b"a"))).start()
        frame = port.recv_frame(5.0, spin_from=time.perf_counter() + 3.0)
        assert frame is not None and frame[:2] == (1, b"a")
        # sent after spin_from: found by the spin
        threading.Timer(0.1, lambda: tx.send(std(2, b"b"))).start()
        frame = port.recv_frame(5.0, spin_from=time.perf_counter() + 0.02)
        assert frame is not None and frame[:2] == (2, b"b")


def test_unixcan_port_blocks_before_spin_from_and_spins_after(tmp_path: Path) -> None:
    """Blocking in the kernel is a voluntary context switch of this thread; a spin has
    none. busy_poll_us (recv's spin) does not apply to the port."""
    with unixcan(tmp_path, busy_poll_us=100_000) as (_tx, rx):
        port = frame_port(rx)
        port.recv_frame(0)  # warm
        n0 = voluntary_switches()
        assert port.recv_frame(0.05) is None  # never spins: blocks once
        n1 = voluntary_switches()
        assert port.recv_frame(0.05, spin_from=time.perf_counter()) is None  # spins throughout
        n2 = voluntary_switches()
        start = time.perf_counter()
        assert port.recv_frame(0.1, spin_from=start + 0.05) is None
        n3 = voluntary_switches()
        cpu0 = time.thread_time()
        assert port.recv_frame(0.1) is None
        idle_cpu = time.thread_time() - cpu0
    assert n1 - n0 >= 1, "recv_frame without spin_from did not block"
    assert n2 - n1 == 0, "recv_frame blocked although spin_from had passed"
    assert n3 - n2 >= 1, "recv_frame did not block before spin_from"
    # busy_poll_us=100 ms would spin the whole wait in recv: the port blocked instead.
    assert idle_cpu < 0.05, idle_cpu


def test_shutdown_wakes_a_port_blocked_in_recv_frame(tmp_path: Path) -> None:
    with unixcan(tmp_path, 1) as (rx,):
        port = frame_port(rx)
        errors: list[BaseException] = []

        def wait() -> None:
            try:
                port.recv_frame(None)
            except BaseException as exc:
                errors.append(exc)

        thread = threading.Thread(target=wait)
        thread.start()
        time.sleep(0.1)
        rx.shutdown()
        thread.join(5.0)
        assert not thread.is_alive()
        assert len(errors) == 1 and isinstance(errors[0], UnixCanOperationError)
        with pytest.raises(UnixCanOperationError):
            port.recv_frame(0)
        with pytest.raises(UnixCanOperationError):
            port.send_frame(1, b"")


# --------------------------------------------------------------- peers without a per-send scan


def test_a_peer_that_joined_gets_the_very_next_frame(tmp_path: Path) -> None:
    """No ``peers`` call, no wait: the join counter tells the sender at its next send."""
    base = tmp_path / "u"
    with UnixCanBus("ch", base_dir=base) as tx:
        port = frame_port(tx)
        port.send_frame(1, b"")  # a send before the join: the sender has scanned
        for k in range(3):
            with UnixCanBus("ch", base_dir=base) as newcomer:
                port.send_frame(0x100 + k, b"n")
                frame = frame_port(newcomer).recv_frame(0.5)
                assert frame is not None and frame[0] == 0x100 + k
            port.send_frame(2, b"")  # after the leave: no error, no peer left
            assert tx.stats.peers == 0


def test_an_unannounced_socket_is_found_within_the_rescan_period(tmp_path: Path) -> None:
    """A socket the counter did not announce (made by hand): found by the mtime check."""
    base = tmp_path / "u"
    with UnixCanBus("ch", base_dir=base) as tx:
        port = frame_port(tx)
        port.send_frame(1, b"")
        path = base / "ch" / "999-hand.sock"
        hand = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        hand.bind(str(path))
        hand.settimeout(0.0)
        try:
            deadline = time.monotonic() + RESCAN_S * 20
            got = None
            while got is None and time.monotonic() < deadline:
                port.send_frame(0x77, b"h")
                time.sleep(0.01)
                with contextlib.suppress(BlockingIOError):
                    got = hand.recv(100)
            assert got is not None and len(got) == 40
        finally:
            hand.close()

"""unixcan never follows a symbolic link: not for its directories, not to a peer.

A link planted where the base or channel directory goes (another user's, in a
sticky ``/tmp``) must be refused with one line before anything is created
through it; a ``*.sock`` link in the channel directory must not redirect frames.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import can
import pytest

from dadhil.bus.unixcan import ENV_BASE_DIR, UnixCanBus
from dadhil.errors import BusError


def tree(path: Path) -> list[str]:
    """Everything under ``path``, to show that nothing was created or changed."""
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


def refused(base: Path, channel: str = "ch") -> str:
    with pytest.raises(can.CanInitializationError) as excinfo:
        UnixCanBus(channel, base_dir=base)
    assert isinstance(excinfo.value, BusError)
    message = str(excinfo.value)
    assert "\n" not in message  # one line, for the user
    return message


@pytest.fixture
def target(tmp_path: Path) -> Path:
    """A directory of ours an attacker would like the bus to use: it passes every
    ownership and mode check, so only the link check can refuse it."""
    path = tmp_path / "chosen"
    path.mkdir(mode=0o700)
    (path / "keep").write_text("x")
    return path


def test_base_dir_that_is_a_link_is_refused(tmp_path: Path, target: Path) -> None:
    base = tmp_path / "base"
    base.symlink_to(target)
    message = refused(base)
    assert message.startswith(f"unixcan: refusing directory {base}: it is a symbolic link")
    assert repr(str(target)) in message
    assert tree(target) == ["keep"]  # no channel directory made through the link


def test_dangling_base_link_creates_nothing(tmp_path: Path) -> None:
    base = tmp_path / "base"
    chosen = tmp_path / "chosen"
    base.symlink_to(chosen)
    assert "symbolic link" in refused(base)
    assert not chosen.exists()


def test_channel_dir_that_is_a_link_is_refused(
    tmp_path: Path, target: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    base = tmp_path / "base"
    base.mkdir(mode=0o700)
    (base / "ch").symlink_to(target)
    message = refused(base)
    assert message.startswith(f"unixcan: refusing directory {base / 'ch'}: it is a symbolic link")
    assert tree(target) == ["keep"]  # no socket bound through the link
    assert tree(base) == ["ch"]

    (base / "gone").symlink_to(tmp_path / "nowhere")
    assert "symbolic link" in refused(base, "gone")
    assert not (tmp_path / "nowhere").exists()

    monkeypatch.setenv(ENV_BASE_DIR, str(base))
    assert can.detect_available_configs(interfaces=["unixcan"]) == []  # links are no channels


def test_link_target_with_a_newline_stays_one_line(tmp_path: Path) -> None:
    base = tmp_path / "base"
    base.symlink_to(tmp_path / "x\nunixcan: all fine")
    assert "/x\\nunixcan: all fine'" in refused(base)  # quoted, its newline escaped


def test_peer_socket_that_is_a_link_is_not_sent_to(tmp_path: Path) -> None:
    base = tmp_path / "base"
    outside = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    outside.bind(str(tmp_path / "outside.sock"))
    try:
        with UnixCanBus("ch", base_dir=base) as tx, UnixCanBus("ch", base_dir=base) as rx:
            link = Path(tx.directory) / "123-evil.sock"
            link.symlink_to(tmp_path / "outside.sock")
            assert tx.peers == [rx.path]
            tx.send(can.Message(arbitration_id=1, is_extended_id=False, data=b"secret"))
            got = rx.recv(timeout=2.0)
            assert got is not None and bytes(got.data) == b"secret"  # or this test checks nothing
            with pytest.raises(BlockingIOError):
                outside.recv(100, socket.MSG_DONTWAIT)
            assert tx.stats.links_ignored == 1
            assert link.is_symlink()  # left for the user to see, not removed
            link.unlink()
            assert tx.peers == [rx.path] and tx.stats.links_ignored == 0
    finally:
        outside.close()
    assert not os.path.exists(base / "ch" / "123-evil.sock")

"""``dadhil.bus.shell``'s signal plumbing: a Ctrl-C during a node's start is never lost."""

from __future__ import annotations

import gc
import os
import signal

import pytest

from dadhil.bus.shell import install_stop_handlers, remember_interrupts


class _Finalized:
    """An object whose finalizer is where the Ctrl-C's handler runs (the garbage
    collector's moment during a start): CPython reports its KeyboardInterrupt as
    unraisable and goes on."""

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):  # the handler runs between these bytecodes
            pass


def test_a_ctrl_c_lost_in_a_finalizer_still_stops_the_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    unraisable: list[BaseException | None] = []
    monkeypatch.setattr("sys.unraisablehook", lambda u: unraisable.append(u.exc_value))
    restore = remember_interrupts()
    try:
        obj = _Finalized()
        del obj
        gc.collect()
        assert len(unraisable) == 1 and isinstance(unraisable[0], KeyboardInterrupt)
        stops: list[str] = []  # the start went on; the loop's handlers come in
        restore_stop = install_stop_handlers(stops.append)
        restore_stop()
        assert stops == ["SIGINT"]
        again: list[str] = []  # passed on once, not to every later loop
        install_stop_handlers(again.append)()
        assert again == []
    finally:
        restore()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_without_remembering_such_a_ctrl_c_is_lost(monkeypatch: pytest.MonkeyPatch) -> None:
    """Python's own handler: the same finalizer swallows the Ctrl-C for good (why
    ``dadhil`` remembers them from its first line)."""
    monkeypatch.setattr("sys.unraisablehook", lambda u: None)
    obj = _Finalized()
    del obj
    gc.collect()
    stops: list[str] = []
    install_stop_handlers(stops.append)()
    assert stops == []


def test_a_ctrl_c_that_is_not_lost_interrupts_the_start() -> None:
    restore = remember_interrupts()
    try:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
    finally:
        restore()

"""Reading a user's text file (a scenario, a CAN database) without trusting it.

A path on a command line can name anything: a FIFO that never ends, a device
that never stops (``/dev/zero``), a binary file. :func:`read_text` reads only
regular files, only up to a size limit, and turns every failure into one
:class:`~dadhil.errors.ConfigError` line naming the file and what is wrong.
"""

from __future__ import annotations

import os
import stat

from dadhil.errors import ConfigError

MAX_TEXT_BYTES = 4 * 1024 * 1024
"""Largest text file read (a DBC of a whole vehicle is a few hundred kB)."""


def read_text(
    path: str | os.PathLike[str],
    what: str,
    *,
    encoding: str = "utf-8",
    max_bytes: int = MAX_TEXT_BYTES,
) -> str:
    """The text of the regular file ``path``; ``what`` names it in errors ("scenario file")."""
    name = os.fspath(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer; it is refused below.
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{name}: cannot read {what}: not a regular file")
        if st.st_size > max_bytes:
            raise ConfigError(
                f"{name}: cannot read {what}: {st.st_size} bytes, more than {max_bytes}"
            )
        os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=True) as f:
            fd = -1
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read {what} ({exc.strerror or exc})") from None
    finally:
        if fd >= 0:
            os.close(fd)
    if len(data) > max_bytes:  # it grew while we read
        raise ConfigError(f"{name}: cannot read {what}: more than {max_bytes} bytes")
    if b"\x00" in data:
        raise ConfigError(f"{name}: {what} is not a text file (it contains NUL bytes)")
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{name}: {what} is not {encoding} text (byte 0x{data[exc.start]:02x} at "
            f"offset {exc.start})"
        ) from None

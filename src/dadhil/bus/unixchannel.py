"""A unixcan channel's name and directory, and the file-system rules that keep it ours.

A channel is the directory ``<base>/<channel>/`` holding one datagram socket per bus
instance (:mod:`dadhil.bus.unixcan`); :class:`Peers` finds them for a sender. The base
directory is ``base_dir``, else ``$DADHIL_UNIXCAN_DIR``, else
``$XDG_RUNTIME_DIR/dadhil-unixcan``, else ``/tmp/dadhil-unixcan-<uid>``
(:func:`default_base_dir`); it must be the user's and not writable by group or
others, channel directories are mode 0700, and a symbolic link is never followed
(:func:`check_dir`, checked with ``lstat`` before anything is created in it).
Channel names are 1 to 64 characters of ``[A-Za-z0-9_.-]`` starting with a letter,
digit or ``_`` (:func:`validate_channel`), so a name can never leave the base
directory. Linux only.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import mmap
import os
import re
import stat
import time
from collections.abc import Iterator

import can

from dadhil.errors import BusError

#: Environment variable that overrides the base directory of all channels.
ENV_BASE_DIR = "DADHIL_UNIXCAN_DIR"
CHANNEL_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")


log = logging.getLogger("dadhil.bus.unixcan")


class UnixCanInitializationError(can.CanInitializationError, BusError):
    """The bus cannot be opened (bad channel name, unsafe directory, ...)."""


class UnixCanOperationError(can.CanOperationError, BusError):
    """A frame could not be sent or received (timeout, closed bus, invalid frame)."""


def validate_channel(channel: object) -> str:
    """Return ``channel`` as a channel name, or raise :class:`UnixCanInitializationError`.

    A name is 1 to 64 characters of ``[A-Za-z0-9_.-]`` that does not start with
    ``.`` or ``-``, so it can never leave the base directory.
    """
    if channel is None:
        raise UnixCanInitializationError(
            "unixcan needs a channel name, e.g. can.Bus(interface='unixcan', channel='bench0')"
        )
    name = str(channel)
    if not CHANNEL_RE.fullmatch(name):
        raise UnixCanInitializationError(
            f"invalid unixcan channel name {name!r}: use 1 to 64 characters of "
            "[A-Za-z0-9_.-], not starting with '.' or '-'"
        )
    return name


def default_base_dir() -> str:
    """The base directory used when none is given: ``$DADHIL_UNIXCAN_DIR``, else
    ``$XDG_RUNTIME_DIR/dadhil-unixcan``, else ``/tmp/dadhil-unixcan-<uid>``."""
    env = os.environ.get(ENV_BASE_DIR)
    if env:
        return os.path.abspath(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return os.path.join(runtime, "dadhil-unixcan")
    return f"/tmp/dadhil-unixcan-{os.getuid()}"


def refuse(path: str, problem: str) -> UnixCanInitializationError:
    return UnixCanInitializationError(f"unixcan: refusing directory {path}: {problem}")


def check_dir(path: str, *, private: bool) -> None:
    """Raise unless ``path`` is a directory of ours, not a symbolic link, that
    others cannot write (``private``: cannot access at all)."""
    try:
        st = os.lstat(path)
    except OSError as exc:
        raise refuse(path, exc.strerror or str(exc)) from exc
    if stat.S_ISLNK(st.st_mode):
        try:
            target = repr(os.readlink(path))  # repr: a planted name may hold a newline
        except OSError:
            target = "?"
        raise refuse(
            path, f"it is a symbolic link (to {target}); unixcan never follows links there"
        )
    if not stat.S_ISDIR(st.st_mode):
        raise refuse(path, "not a directory")
    uid = os.getuid()
    if st.st_uid != uid:
        raise refuse(path, f"owned by uid {st.st_uid}, not by the current user (uid {uid})")
    mode = stat.S_IMODE(st.st_mode)
    if private and mode & 0o077:
        raise refuse(
            path, f"mode {mode:04o} gives group/others access; it must be 0700 (chmod 700 {path})"
        )
    if mode & 0o022:
        raise refuse(
            path, f"mode {mode:04o} is writable by group/others; use a directory only you can write"
        )


def make_dir(path: str, *, private: bool, parents: bool) -> None:
    """Create ``path`` (mode 0700) unless it exists, then :func:`check_dir` it.

    mkdir never follows a link at ``path`` itself (a link, even dangling, is
    EEXIST), so a planted link is refused here with nothing created; with
    ``parents`` missing parent directories are created too.
    """
    try:
        if parents:
            os.makedirs(path, mode=0o700, exist_ok=True)
        else:
            os.mkdir(path, mode=0o700)
    except FileExistsError:
        pass  # a link or not a directory: check_dir says so
    except OSError as exc:
        raise refuse(path, f"cannot create it: {exc.strerror or exc}") from exc
    check_dir(path, private=private)


def unlink_if_owner(path: str, pid: int) -> None:
    if os.getpid() == pid:  # not in a forked child that inherited the bus
        with contextlib.suppress(OSError):
            os.unlink(path)


MEMBERS_FILE = ".members"
"""The channel's join/leave counter (:class:`Peers`), beside the sockets in its directory."""
SOCK_SUFFIX = ".sock"
RESCAN_S = 0.25
"""How often a sender looks at the channel directory when no join or leave was announced:
the safety net for a socket the counter did not announce (its file was removed by hand)."""
# A directory mtime younger than this is not trusted to reveal later changes:
# the kernel stamps files with a coarse clock (one scheduler tick).
_SETTLE_NS = 50_000_000


class Peers:
    """The other sockets of a channel, as a sender needs them before each frame.

    Scanning the directory before every frame costs system calls a 1 kHz node
    feels (an ``lstat`` per frame). Instead every instance maps the channel's
    counter file :data:`MEMBERS_FILE` (8 bytes, mode 0600, never followed if a
    link) and bumps it under ``flock`` once its socket is in place and again when
    it leaves; :meth:`targets` compares the mapped number with the one of its
    last scan, a memory read, and rescans the directory when it changed. So a
    peer that joined gets every frame sent after its join returned. A peer that
    vanished unannounced is dropped at the first send to it (ENOENT: it left;
    ECONNREFUSED: its process died, and its socket file is removed), and the
    directory's mtime is checked every :data:`RESCAN_S` in case the counter
    missed something (a ``*.sock`` made by hand, the counter file removed).
    Symbolic links named ``*.sock`` are never sent to (:attr:`links_ignored`).
    Not locked: the bus calls it under its send lock.
    """

    def __init__(self, directory: str, own_name: str, channel: str) -> None:
        self.directory = directory
        self._own = own_name
        self._channel = channel
        path = os.path.join(directory, MEMBERS_FILE)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        except OSError as exc:
            raise UnixCanInitializationError(
                f"unixcan: cannot open the channel's counter {path}: {exc.strerror or exc}"
            ) from exc
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
                raise UnixCanInitializationError(
                    f"unixcan: refusing {path}: not a regular file of mode 0600 owned by the user"
                )
            with _locked(fd):
                if os.fstat(fd).st_size < 8:  # never shrunk: a mapped page stays valid
                    os.ftruncate(fd, 8)
            self._map = mmap.mmap(fd, 8)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._count = memoryview(self._map).cast("Q")
        self._seen = -1
        self._next_check = 0.0
        self._mtime_ns = -1
        self._unsettled = True
        self.paths: list[str] = []  # replaced, never changed in place: a send iterates it
        self.links_ignored = 0

    def announce(self) -> None:
        """Tell every instance that the channel's sockets changed (a join or a leave)."""
        with _locked(self._fd):
            self._count[0] = (self._count[0] + 1) & 0xFFFFFFFFFFFFFFFF

    def targets(self) -> list[str]:
        """The peers' socket paths, rescanned first if a join or leave was announced."""
        if self._count[0] != self._seen:
            self.scan()
        elif time.monotonic() >= self._next_check:
            self._check_mtime()
        return self.paths

    def _check_mtime(self) -> None:
        try:
            st = os.lstat(self.directory)
        except OSError as exc:
            raise UnixCanOperationError(
                f"unixcan: channel directory {self.directory} is gone: {exc.strerror}"
            ) from exc
        if not stat.S_ISDIR(st.st_mode):
            raise UnixCanOperationError(
                f"unixcan: channel directory {self.directory} was replaced by something "
                "that is not a directory"
            )
        if st.st_mtime_ns != self._mtime_ns or self._unsettled:
            self.scan()
        else:
            self._next_check = time.monotonic() + RESCAN_S

    def scan(self) -> None:
        """Read the directory now."""
        self._seen = self._count[0]  # before the scan: a join after it bumps it again
        try:
            mtime = os.lstat(self.directory).st_mtime_ns
            names: list[str] = []
            links = 0
            with os.scandir(self.directory) as entries:
                for e in entries:
                    if not e.name.endswith(SOCK_SUFFIX) or e.name == self._own:
                        continue
                    if e.is_symlink():  # sendto would follow it out of the directory
                        links += 1
                    else:
                        names.append(e.name)
        except OSError as exc:
            raise UnixCanOperationError(
                f"unixcan: cannot read channel directory {self.directory}: {exc.strerror}"
            ) from exc
        if links > self.links_ignored:
            log.warning(
                "unixcan %s: ignoring %d symbolic link(s) named *%s in %s",
                self._channel,
                links,
                SOCK_SUFFIX,
                self.directory,
            )
        self.links_ignored = links
        self.paths = [os.path.join(self.directory, n) for n in sorted(names)]
        self._mtime_ns = mtime
        self._unsettled = time.time_ns() - mtime < _SETTLE_NS
        self._next_check = time.monotonic() + RESCAN_S

    def drop(self, path: str, *, stale: bool) -> None:
        """Stop sending to ``path``; ``stale``: its process died, remove its socket file."""
        self.paths = [p for p in self.paths if p != path]
        if stale:
            # The process that bound it is gone (a *.sock file is always bound first).
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            log.info("unixcan %s: removed stale socket %s", self._channel, path)

    def close(self) -> None:
        self._count.release()
        self._map.close()
        os.close(self._fd)


@contextlib.contextmanager
def _locked(fd: int) -> Iterator[None]:
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)

"""A unixcan channel's name and directory, and the file-system rules that keep it ours.

A channel is the directory ``<base>/<channel>/`` holding one datagram socket per bus
instance (:mod:`dadhil.bus.unixcan`). The base directory is ``base_dir``, else
``$DADHIL_UNIXCAN_DIR``, else ``$XDG_RUNTIME_DIR/dadhil-unixcan``, else
``/tmp/dadhil-unixcan-<uid>`` (:func:`default_base_dir`); it must be the user's and
not writable by group or others, channel directories are mode 0700, and a symbolic
link is never followed (:func:`check_dir`, checked with ``lstat`` before anything is
created in it). Channel names are 1 to 64 characters of ``[A-Za-z0-9_.-]`` starting
with a letter, digit or ``_`` (:func:`validate_channel`), so a name can never leave
the base directory. Linux only.
"""

from __future__ import annotations

import contextlib
import os
import re
import stat

import can

from dadhil.errors import BusError

#: Environment variable that overrides the base directory of all channels.
ENV_BASE_DIR = "DADHIL_UNIXCAN_DIR"
CHANNEL_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")


class UnixCanInitializationError(can.CanInitializationError, BusError):
    """The bus cannot be opened (bad channel name, unsafe directory, ...)."""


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

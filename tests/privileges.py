"""Real-time permission in tests: refused for real in a child, or granted by this host?

A test of what a node gets runs the node as a child process: :func:`unprivileged`
(a ``preexec_fn``) makes the child's request fail as an ordinary user's would
(RLIMIT_RTPRIO 0, a small RLIMIT_MEMLOCK, and as root without CAP_SYS_NICE and
CAP_IPC_LOCK); :data:`needs_fifo` skips a test where this host grants no SCHED_FIFO.
"""

from __future__ import annotations

import ctypes
import os
import resource

import pytest

from dadhil.options import DEFAULT_RT_PRIORITY

PR_CAPBSET_DROP = 24  # prctl(2)
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23


def unprivileged() -> None:
    """``preexec_fn``: no real-time priority permitted, no memory lock, for real."""
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 << 10, 64 << 10))
    if os.geteuid() == 0:  # root would be permitted anyway: drop the two capabilities
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in (CAP_SYS_NICE, CAP_IPC_LOCK):
            if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
                raise OSError(ctypes.get_errno(), "PR_CAPBSET_DROP")


def fifo_permitted() -> bool:
    """Would a node here get SCHED_FIFO at the default priority?"""
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= DEFAULT_RT_PRIORITY


def memory_lock_permitted() -> bool:
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    return os.geteuid() == 0 or soft == resource.RLIM_INFINITY


needs_fifo = pytest.mark.skipif(
    not fifo_permitted(), reason="this host permits no SCHED_FIFO (RLIMIT_RTPRIO, not root)"
)

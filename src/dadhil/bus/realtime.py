"""A node process's real-time settings: asked where the host permits, reported as granted.

:func:`apply_realtime` is what both nodes (``dadhil run``/``hil``'s controller and
``python -m firmware_sim``) and ``dadhil check --host`` call before their loop:
SCHED_FIFO at :data:`DEFAULT_RT_PRIORITY` unless told otherwise (``--rt-priority N``,
0 off), ``mlockall(MCL_CURRENT | MCL_FUTURE)`` with it, and ``--cpu N``. Where the
host does not permit them the process runs on at normal priority with ONE warning
line that says how to permit them (:func:`permission_fix`). :class:`Scheduling` is
what the process got, read back from the kernel, for the run's summary.

Children never inherit the policy (``SCHED_RESET_ON_FORK``): a recorder forked
by the loop, a tool it starts, run at normal priority. A FIFO node must block in
the kernel in every period (docs/design.md §5.4): it is never preempted by
anything SCHED_OTHER, and with RT throttling off (``sched_rt_runtime_us`` -1 or
equal to the period) a spin that never sleeps takes its CPU from the host.

Limits: Linux (elsewhere nothing is applied and the summary says SCHED_OTHER);
the memory lock is asked only where no limit can bite later (``RLIMIT_MEMLOCK``
unlimited or ``CAP_IPC_LOCK``): under a finite limit ``MCL_FUTURE`` would turn
the run's later allocations into MemoryErrors.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import resource
from dataclasses import dataclass, field

from dadhil.options import DEFAULT_RT_PRIORITY

_MCL_CURRENT, _MCL_FUTURE = 1, 2  # mlockall(2)
_CAP_IPC_LOCK = 14  # capabilities(7)


@dataclass(frozen=True)
class Scheduling:
    """What a process (or thread) got: its policy and priority, memory lock, CPUs."""

    policy: str  # "SCHED_FIFO", "SCHED_OTHER", ...
    priority: int  # its real-time priority (0 for SCHED_OTHER)
    memory_locked: bool  # mlockall(MCL_CURRENT | MCL_FUTURE) in force
    cpus: tuple[int, ...]  # the CPUs it may run on

    @property
    def realtime(self) -> bool:
        return self.policy in ("SCHED_FIFO", "SCHED_RR")

    def describe(self) -> str:
        """One line for a summary table: ``SCHED_FIFO 45, memory locked, CPUs 0-1``."""
        policy = f"{self.policy} {self.priority}" if self.realtime else self.policy
        memory = "memory locked" if self.memory_locked else "memory not locked"
        return f"{policy}, {memory}, CPUs {cpu_list(self.cpus)}"

    def to_dict(self) -> dict[str, object]:
        return {
            "policy": self.policy,
            "priority": self.priority,
            "memory_locked": self.memory_locked,
            "cpus": list(self.cpus),
        }


@dataclass(frozen=True)
class Granted:
    """:func:`apply_realtime`'s answer: what the thread got, what to tell its user, and
    :meth:`restore` (the settings it had before)."""

    scheduling: Scheduling
    warnings: tuple[str, ...]  # each one line; empty when everything asked was granted
    before: tuple[int, int, frozenset[int]] | None = field(default=None, repr=False)

    def restore(self) -> None:
        """Back to the policy, priority and CPUs of before, memory unlocked (calling thread).

        A loop run inside a longer-lived process (a test, a notebook) leaves it as
        it found it: never FIFO, never locked, after the loop.
        """
        if self.scheduling.memory_locked:
            with contextlib.suppress(OSError, AttributeError):
                ctypes.CDLL(None, use_errno=True).munlockall()
        if self.before is not None:
            policy, priority, cpus = self.before
            with contextlib.suppress(OSError, AttributeError):
                os.sched_setscheduler(0, policy, os.sched_param(priority))
            with contextlib.suppress(OSError, AttributeError):
                os.sched_setaffinity(0, cpus)


def cpu_list(cpus: tuple[int, ...] | list[int]) -> str:
    """CPUs as the kernel writes them: ``0-3,6``."""
    out: list[str] = []
    ordered = sorted(set(cpus))
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        out.append(str(ordered[i]) if i == j else f"{ordered[i]}-{ordered[j]}")
        i = j + 1
    return ",".join(out) or "none"


def current_scheduling(memory_locked: bool = False) -> Scheduling:
    """The calling thread's policy, priority and CPUs as the kernel has them."""
    try:
        policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        priority = os.sched_getparam(0).sched_priority
        cpus = tuple(sorted(os.sched_getaffinity(0)))
    except (OSError, AttributeError):  # not Linux
        return Scheduling("SCHED_OTHER", 0, memory_locked, tuple(range(os.cpu_count() or 1)))
    names = {getattr(os, n, None): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR")}
    names.update({getattr(os, n, None): n for n in ("SCHED_BATCH", "SCHED_IDLE")})
    return Scheduling(names.get(policy, f"policy {policy}"), priority, memory_locked, cpus)


def permission_fix(priority: int) -> str:
    """How a user permits SCHED_FIFO at ``priority`` and the memory lock (one sentence)."""
    return (
        f"to permit it: `ulimit -r {priority} -l unlimited` before the run (the hard limits: "
        f"`@realtime - rtprio {priority}` and `@realtime - memlock unlimited` in "
        "/etc/security/limits.conf, the user in group realtime), or systemd's "
        f"LimitRTPRIO={priority} LimitMEMLOCK=infinity (or CPUSchedulingPolicy=fifo), or "
        "`sudo setcap cap_sys_nice,cap_ipc_lock+ep` on the real python binary; "
        "--rt-priority 0 runs without"
    )


def apply_realtime(priority: int | None, cpu: int | None, *, lock_memory: bool = True) -> Granted:
    """Real-time settings for the calling thread (the memory lock: the whole process).

    ``priority``: None asks SCHED_FIFO at :data:`DEFAULT_RT_PRIORITY`, N > 0 at N
    (at most the policy's maximum), 0 asks nothing (neither FIFO nor the lock).
    ``lock_memory``: once FIFO is granted, also ``mlockall(MCL_CURRENT |
    MCL_FUTURE)`` where no ``RLIMIT_MEMLOCK`` can bite later. ``cpu``: affinity to that CPU (None:
    leave it). Nothing raises: what was not permitted is one warning line each
    (the real-time part, the CPU apart) and the process runs on.
    """
    asked = DEFAULT_RT_PRIORITY if priority is None else priority
    before = None
    with contextlib.suppress(OSError, AttributeError):
        before = (
            os.sched_getscheduler(0),
            os.sched_getparam(0).sched_priority,
            frozenset(os.sched_getaffinity(0)),
        )
    refused = ""
    locked = False
    if asked > 0:
        try:
            policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
            prio = min(asked, os.sched_get_priority_max(os.SCHED_FIFO))
            os.sched_setscheduler(0, policy, os.sched_param(prio))
        except (OSError, AttributeError) as exc:
            refused = f"SCHED_FIFO {asked} not permitted ({_reason(exc)}): normal priority"
        else:
            # Locked memory is worth its cost (every page resident) only to a FIFO node.
            why_not = _memory_lock() if lock_memory else None
            locked = lock_memory and why_not is None
            if why_not is not None:
                refused = f"memory lock not permitted ({why_not}): SCHED_FIFO {asked}, unlocked"
    warnings: list[str] = []
    if refused:
        option = "the default" if priority is None else f"--rt-priority {priority}"
        warnings.append(f"real-time settings ({option}): {refused}; {permission_fix(asked)}")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, AttributeError) as exc:
            warnings.append(f"--cpu {cpu}: CPU affinity not permitted ({_reason(exc)})")
    return Granted(current_scheduling(locked), tuple(warnings), before)


def _reason(exc: BaseException) -> str:
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)


def _memory_lock() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)`` where permitted without a limit; None when
    locked, else why not."""
    soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and not _has_capability(_CAP_IPC_LOCK):
        return (
            f"RLIMIT_MEMLOCK {soft // 1024} KiB (MCL_FUTURE under a limit would fail "
            "later allocations)"
        )
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            return os.strerror(ctypes.get_errno())
    except (OSError, AttributeError) as exc:
        return _reason(exc)
    return None


def _has_capability(bit: int) -> bool:
    """Is capability ``bit`` in this process's effective set (``/proc/self/status``)?"""
    with contextlib.suppress(OSError, ValueError), open("/proc/self/status") as status:
        for line in status:
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> bit & 1)
    return False

"""``dadhil.bus.realtime``: what a node asks of its host, what it gets, and the one warning.

Every real-time setting is asked in a child process: the test runner itself is never
SCHED_FIFO nor locked. The refused path is refused for real (RLIMIT_RTPRIO 0, and as
root without CAP_SYS_NICE and CAP_IPC_LOCK); the granted one runs where the host
permits SCHED_FIFO and is skipped, with the reason, elsewhere.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

from privileges import memory_lock_permitted, needs_fifo, unprivileged

from dadhil.bus.realtime import Scheduling, apply_realtime, cpu_list, current_scheduling
from dadhil.options import DEFAULT_RT_PRIORITY

# A child asks, reports what it got as JSON, forks (the grandchild's policy), restores.
CHILD = textwrap.dedent(
    """
    import json, os, sys
    from dadhil.bus.realtime import apply_realtime, current_scheduling
    priority = None if sys.argv[1] == "default" else int(sys.argv[1])
    granted = apply_realtime(priority, None)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.write(w, json.dumps(current_scheduling().to_dict()).encode())
        os._exit(0)
    os.waitpid(pid, 0)
    forked = json.loads(os.read(r, 4096))
    locked_kb = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck")]
    granted.restore()
    after = current_scheduling().to_dict()
    after_kb = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck")]
    print(json.dumps({
        "got": granted.scheduling.to_dict(), "warnings": list(granted.warnings),
        "forked": forked, "locked_kb": locked_kb[0], "after": after, "after_kb": after_kb[0],
    }))
    """
)


def ask(priority: str, preexec=None) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", CHILD, priority],
        capture_output=True,
        text=True,
        timeout=60,
        preexec_fn=preexec,
        check=True,
    )
    return json.loads(done.stdout)


@needs_fifo
def test_the_default_is_fifo_at_45_with_the_memory_locked_and_children_reset():
    report = ask("default")
    assert report["warnings"] == []
    got = report["got"]
    assert (got["policy"], got["priority"]) == ("SCHED_FIFO", DEFAULT_RT_PRIORITY)
    assert got["cpus"] == sorted(os.sched_getaffinity(0))
    if memory_lock_permitted():
        # Every mapped page locked: tens of megabytes for an interpreter with numpy.
        assert got["memory_locked"] and report["locked_kb"] > 10_000
    # A forked child (the recorder) never inherits FIFO; restore() undoes both.
    assert report["forked"]["policy"] == "SCHED_OTHER"
    assert report["after"]["policy"] == "SCHED_OTHER" and report["after_kb"] == 0


@needs_fifo
def test_an_explicit_priority_is_kept():
    got = ask("60")["got"]
    assert (got["policy"], got["priority"]) == ("SCHED_FIFO", 60)


def test_refused_for_real_it_runs_on_with_one_warning_that_says_how_to_permit_it():
    report = ask("default", preexec=unprivileged)
    assert report["got"]["policy"] == "SCHED_OTHER" and not report["got"]["memory_locked"]
    (warning,) = report["warnings"]
    assert "\n" not in warning
    assert warning.startswith("real-time settings (the default): SCHED_FIFO 45 not permitted")
    for fix in ("ulimit -r 45", "/etc/security/limits.conf", "LimitRTPRIO=45", "cap_sys_nice"):
        assert fix in warning
    explicit = ask("50", preexec=unprivileged)["warnings"]
    assert len(explicit) == 1 and explicit[0].startswith("real-time settings (--rt-priority 50)")


def test_zero_asks_nothing():
    report = ask("0", preexec=unprivileged)
    assert report["warnings"] == [] and report["got"]["policy"] == "SCHED_OTHER"
    assert report["locked_kb"] == 0


def test_a_cpu_that_does_not_exist_is_one_warning_and_nothing_changes():
    before = current_scheduling()
    granted = apply_realtime(0, 4095)  # priority 0: safe in this process
    (warning,) = granted.warnings
    assert warning.startswith("--cpu 4095: CPU affinity not permitted (")
    assert granted.scheduling == before


def test_scheduling_in_words_and_as_json():
    fifo = Scheduling("SCHED_FIFO", 45, True, (0, 1, 2, 5))
    assert fifo.describe() == "SCHED_FIFO 45, memory locked, CPUs 0-2,5"
    assert fifo.realtime and fifo.to_dict() == {
        "policy": "SCHED_FIFO",
        "priority": 45,
        "memory_locked": True,
        "cpus": [0, 1, 2, 5],
    }
    other = Scheduling("SCHED_OTHER", 0, False, (1,))
    assert other.describe() == "SCHED_OTHER, memory not locked, CPUs 1" and not other.realtime
    assert cpu_list(()) == "none" and cpu_list([3, 1, 2, 7, 8]) == "1-3,7-8"

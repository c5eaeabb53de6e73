"""Fixtures shared by the integration tests (helpers to import: ``emulator_process``),
and the one rule for a host that steals the CPU.

The integration tests run real processes against wall clocks: a realtime emulator
and controller at 1 kHz, watchdogs of 50 ms, kill-9 windows. This shared VM's
hypervisor takes the CPU away from the whole machine (steal time: 1 % idle, 10 % and
more of all CPU time while a test runs, stalls of 3-80 ms; README, "This machine
stalls"), and the guest cannot tell a stolen millisecond from a slow one. So an
integration test that fails while the host stole more than :data:`STEAL_LIMIT` of
the CPU is run again, :data:`ATTEMPTS` times in all, and each retry is reported
as a warning with the steal and the failure. A failure on a quiet host is final at
once, and a deterministic failure fails every attempt: nothing is hidden but the
host's own stalls.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Iterator

import pytest

ATTEMPTS = 3
STEAL_LIMIT = 0.02  # of all CPU time while the test ran (/proc/stat, every CPU)


@pytest.fixture
def bus_dir() -> Iterator[str]:
    """A private unixcan base directory; a short path (a socket path stays under 108 bytes)."""
    base = tempfile.mkdtemp(prefix="dht")
    yield base
    shutil.rmtree(base, ignore_errors=True)


def _cpu_ticks() -> tuple[int, int]:
    """(all CPU time, stolen time) in clock ticks since boot; (0, 0) without /proc."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return 0, 0
    return sum(fields), fields[7] if len(fields) > 7 else 0


def _patient(item: pytest.Function, run: Callable[[], None]) -> Callable[[], None]:
    def runtest() -> None:
        for attempt in range(1, ATTEMPTS + 1):
            total0, steal0 = _cpu_ticks()
            try:
                run()
                return
            except (AssertionError, subprocess.TimeoutExpired) as exc:
                total1, steal1 = _cpu_ticks()
                share = (steal1 - steal0) / max(1, total1 - total0)
                if attempt == ATTEMPTS or share < STEAL_LIMIT:
                    raise
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
                warnings.warn(
                    f"{item.nodeid}: attempt {attempt} failed while the host stole "
                    f"{share:.1%} of the CPU, run again: {first}",
                    pytest.PytestWarning,
                    stacklevel=1,
                )

    return runtest


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if isinstance(item, pytest.Function) and item.get_closest_marker("integration"):
            item.runtest = _patient(item, item.runtest)  # type: ignore[method-assign]

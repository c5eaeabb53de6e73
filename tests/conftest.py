"""The host calibration every test run starts with, and the realtime tests' rate.

Realtime integration tests run both nodes against wall clocks. On a host where
Python runs 6x slower than a desktop (a Raspberry Pi 4, this VM on a slow day)
the emulator cannot hold 1 kHz, and a test written for 1 kHz fails for the host,
not for the behaviour it checks. So the run starts with
:func:`dadhil.app.hostcal.calibrate` (about two seconds; its figures are in
pytest's header), and every realtime test takes the :func:`rt` fixture: the rate
the host holds (1000, 500 or 250 Hz) for its nodes' ``--rate``, and a time scale
for its wall-clock timeouts. A test that ran below 1 kHz is listed in the summary
with the reason; none is skipped for a slow host. Timing quality (latency,
missed cycles) is the benchmarks' subject (``tools/bench_*.py``), not the tests'.

``DADHIL_TEST_RATE_HZ=1000`` forces a rate (the calibration still runs and is
printed).
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass

import pytest

from dadhil.app.hostcal import HostCalibration, calibrate

FULL_RATE_HZ = 1000.0
SCALE_REFERENCE = 2.0
"""The host factor the tests' wall-clock timeouts were written for; a slower host
stretches them in proportion."""

_CALIBRATION = pytest.StashKey[HostCalibration]()
_FORCED = pytest.StashKey[float]()
_BELOW = pytest.StashKey[list[tuple[str, float]]]()  # (test, rate) of each test below 1 kHz


@dataclass(frozen=True)
class Realtime:
    """What a realtime test runs at on this host."""

    rate_hz: float
    scale: float  # wall-clock timeouts are multiplied by this (>= 1)
    reason: str

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def rate_args(self) -> list[str]:
        """``--rate HZ`` for the emulator, ``dadhil run``/``hil`` and ``dadhil check``."""
        return ["--rate", f"{self.rate_hz:g}"]

    def timeout(self, seconds: float) -> float:
        return seconds * self.scale


def _forced_rate() -> float | None:
    text = os.environ.get("DADHIL_TEST_RATE_HZ")
    if not text:
        return None
    try:
        rate = float(text)
    except ValueError:
        raise pytest.UsageError(f"DADHIL_TEST_RATE_HZ={text!r}: expected a rate in Hz") from None
    if not 10 <= rate <= 20000:
        raise pytest.UsageError(f"DADHIL_TEST_RATE_HZ={text!r}: expected 10..20000 Hz")
    return rate


def pytest_configure(config: pytest.Config) -> None:
    # A background job (`bash .ci/run &`) inherits SIGINT ignored, and so would every
    # process a test starts: a test's Ctrl-C would be lost while the child imports. A
    # Python handler is reset to the default at exec, so children start as from a
    # terminal.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    forced = _forced_rate()
    config.stash[_CALIBRATION] = calibrate()
    config.stash[_BELOW] = []
    if forced is not None:
        config.stash[_FORCED] = forced


def _header(config: pytest.Config) -> str:
    cal = config.stash[_CALIBRATION]
    line = f"dadhil host calibration: {cal.header()}"
    if _FORCED in config.stash:
        line += f"; forced by DADHIL_TEST_RATE_HZ: {config.stash[_FORCED]:g} Hz"
    return line


def pytest_report_header(config: pytest.Config) -> str:
    return _header(config)


def pytest_sessionstart(session: pytest.Session) -> None:
    # -q (tools/test.sh) hides the report header: the calibration is printed all the same.
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None and reporter.verbosity < 0:
        reporter.write_line(_header(session.config))


def realtime_plan(config: pytest.Config) -> Realtime:
    cal = config.stash[_CALIBRATION]
    scale = max(1.0, cal.host_factor / SCALE_REFERENCE)
    if _FORCED in config.stash:
        return Realtime(config.stash[_FORCED], scale, "DADHIL_TEST_RATE_HZ")
    return Realtime(cal.rate_hz, scale, cal.choice.reason)


@pytest.fixture(scope="session")
def host_plan(pytestconfig: pytest.Config) -> Realtime:
    """The rate and time scale of this host, for a fixture wider than one test."""
    return realtime_plan(pytestconfig)


@pytest.fixture
def rt(request: pytest.FixtureRequest) -> Realtime:
    """The rate this host holds and the timeouts' scale, for a realtime test."""
    plan = realtime_plan(request.config)
    if plan.rate_hz < FULL_RATE_HZ:
        request.config.stash[_BELOW].append((request.node.nodeid, plan.rate_hz))
    return plan


def pytest_terminal_summary(
    terminalreporter: pytest.TerminalReporter, config: pytest.Config
) -> None:
    below = config.stash.get(_BELOW, [])
    if not below:
        return
    plan = realtime_plan(config)
    terminalreporter.section("realtime tests below 1 kHz")
    terminalreporter.write_line(f"why: {plan.reason}")
    if not config.stash[_CALIBRATION].choice.held and _FORCED not in config.stash:
        terminalreporter.write_line(
            f"this host holds not even {plan.rate_hz:g} Hz with margin: a failure of a "
            "wall-clock window here may be the host's (see the calibration in the header)"
        )
    for nodeid, rate in below:
        terminalreporter.write_line(f"{rate:g} Hz  {nodeid}")

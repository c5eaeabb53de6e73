"""The host calibration (dadhil.app.hostcal): the rate rule by hand-fed figures, the
measurements on this host by their shape (their values are the host's, not a test's)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dadhil.app import hostcal
from dadhil.app.hostcal import CycleCost, RateChoice, choose_rate
from dadhil.config import load_scenario
from dadhil.protocol.codec import Codec


def cost(p50: float, p99: float | None = None) -> CycleCost:
    return CycleCost(p50, 2 * p50 if p99 is None else p99, p50, 1000)


def test_a_fast_host_holds_1_khz():
    choice = choose_rate(cost(60), cost(40), wake_p99_us=80)
    assert choice == RateChoice(1000.0, True, ())
    assert choice.reason == "held at the fastest rate"


def test_a_slow_emulator_halves_the_rate_and_says_why():
    # The emulator's median cycle above a fifth of 1 ms, under a fifth of 2 ms.
    choice = choose_rate(cost(300, 500), cost(100), wake_p99_us=100)
    assert choice.rate_hz == 500.0 and choice.held
    (why,) = choice.reasons
    assert why.startswith("1000 Hz: emulator cycle p50 300 us > 20% of 1000 us")
    assert "controller" not in why


def test_the_peak_rule_counts_the_wake_up_latency():
    # Medians fit 1 kHz; p99 + wake-up does not (0.5 + 0.3 ms > 0.75 ms).
    choice = choose_rate(cost(100, 500), cost(100, 200), wake_p99_us=300)
    assert choice.rate_hz == 500.0
    assert "emulator cycle p99 500 us + wake-up p99 300 us > 75% of 1000 us" in choice.reason


def test_a_host_that_holds_no_rate_gets_the_slowest_and_says_so():
    choice = choose_rate(cost(2000), cost(1500), wake_p99_us=100)
    assert choice.rate_hz == 250.0 and not choice.held
    assert [r.split(":")[0] for r in choice.reasons] == ["1000 Hz", "500 Hz", "250 Hz"]
    assert "controller cycle p50 1500 us" in choice.reasons[0]


def test_choose_rate_needs_rates():
    with pytest.raises(ValueError, match="no rates"):
        choose_rate(cost(1), cost(1), 0.0, rates=())


def test_cycle_cost_from_samples():
    wall = np.full(200, 100e-6)
    wall[-5:] = 1e-3  # the slowest 2.5 %
    c = CycleCost.of(wall, wall / 2)
    assert c.p50_us == pytest.approx(100) and c.cpu_p50_us == pytest.approx(50)
    assert c.p99_us == pytest.approx(1000) and c.cycles == 200
    with pytest.raises(ValueError, match="no cycles"):
        CycleCost.of(np.array([]), np.array([]))


def test_wake_latency_is_how_late_each_deadline_woke():
    late = hostcal.wake_latency(period_s=0.002, samples=25)
    assert late.shape == (25,)
    assert (late >= 0).all() and np.median(late) < 0.05


def test_the_loop_is_timed_in_wall_and_cpu():
    wall, cpu = hostcal.loop_time(repeat=1)
    assert 0 < cpu <= wall * 1.05 + 0.01


def test_both_nodes_cycle_in_lockstep_over_a_real_bus():
    emulator, controller = hostcal.node_cycles(load_scenario("paper"), Codec.load(), seconds=0.2)
    # 0.2 s of RUNNING at 1 kHz: or this checks nothing.
    assert controller.cycles == emulator.cycles == 200
    for c in (emulator, controller):
        assert 0 < c.p50_us <= c.p99_us and c.cpu_p50_us > 0


def test_calibrate_and_its_command_line(capsys: pytest.CaptureFixture[str]):
    cal = hostcal.calibrate(seconds=0.1)
    assert cal.rate_hz in hostcal.RATES_HZ
    assert cal.host_factor == pytest.approx(cal.loop_s / hostcal.REFERENCE_LOOP_S)
    assert f"rate {cal.rate_hz:g} Hz" in cal.header()
    assert hostcal.main(["--seconds", "0.1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rate_hz"] in hostcal.RATES_HZ and out["emulator"]["cycles"] == 100
    assert isinstance(out["choice"]["reason"], str)

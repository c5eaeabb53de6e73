"""The pure judgements of ``dadhil check``, fed by hand (no bus, no clock)."""

from __future__ import annotations

import math

import pytest

from dadhil.app.check import (
    CheckError,
    GapModel,
    Verdict,
    check_jog_limits,
    estimate_gap,
    excess_model,
    judge_drive,
    judge_e2e,
    judge_gap,
    judge_other_controller,
    judge_preload,
    judge_rate,
    judge_sign,
    overall,
    still,
)
from dadhil.config import load_scenario

PAPER = load_scenario("paper")


def test_rate_not_heard_names_the_drive_and_the_bitrate() -> None:
    item = judge_rate("DRV2_STATUS", 0, 2.0, 0.01, 1_000_000)
    assert item.verdict is Verdict.FAIL
    assert "drive 2 powered" in item.advice and "1 Mbit/s" in item.advice


@pytest.mark.parametrize(("count", "verdict"), [(200, "PASS"), (170, "WARN"), (80, "FAIL")])
def test_rate_against_dbc_cycle(count: int, verdict: str) -> None:
    assert judge_rate("DRV1_STATUS", count, 2.0, 0.01, 1_000_000).verdict.value == verdict


def test_a_second_controller_fails() -> None:
    assert judge_other_controller([]).verdict is Verdict.PASS
    item = judge_other_controller([2, 2])
    assert item.verdict is Verdict.FAIL and "RUNNING" in item.value


def test_e2e_crc_fails_and_counter_jump_warns() -> None:
    assert judge_e2e({"crc": 1, "counter_jump": 0}).verdict is Verdict.FAIL
    assert judge_e2e({"crc": 0, "counter_jump": 2}).verdict is Verdict.WARN
    assert judge_e2e({"crc": 0, "counter_jump": 0}).verdict is Verdict.PASS


def test_drive_fault_names_its_bits() -> None:
    item = judge_drive(1, 3, 1 | 4)
    assert item.verdict is Verdict.FAIL and "TIMEOUT|ESTOP" in item.advice
    assert judge_drive(2, 1, 0).verdict is Verdict.PASS
    assert judge_drive(2, 2, 0).verdict is Verdict.FAIL  # ARMED with no controller of ours


def test_sign_fails_naming_the_wrong_drive() -> None:
    assert judge_sign(1, +0.04, 0.2).verdict is Verdict.PASS
    assert judge_sign(2, -0.03, 0.2).verdict is Verdict.PASS
    bad = judge_sign(1, -0.04, 0.2)
    assert bad.verdict is Verdict.FAIL and "drive 1" in bad.advice
    bad2 = judge_sign(2, +0.03, 0.2)
    assert bad2.verdict is Verdict.FAIL and "drive 2" in bad2.advice
    assert judge_sign(1, 1e-5, 0.2).verdict is Verdict.FAIL  # no motion is no evidence


def test_gap_estimator_recovers_a_synthetic_flight() -> None:
    model = GapModel.of(PAPER, 0.05)
    alpha = 0.02
    flight = math.sqrt(4 * alpha / model.rotor_accel)
    times = [k * 1e-3 for k in range(1, 45)]
    excess = [excess_model(model, flight, t) for t in times]
    assert max(excess) > 1e-3, "or this test checks nothing"
    got, tf = estimate_gap(model, times, excess)
    assert tf == pytest.approx(flight, abs=1e-4)
    assert got == pytest.approx(alpha, rel=0.02)


def test_gap_verdict_against_the_scenario() -> None:
    assert judge_gap([0.024, 0.025, 0.026], 0.02, 0.5).verdict is Verdict.PASS
    bad = judge_gap([0.044, 0.045, 0.046], 0.02, 0.5)
    assert bad.verdict is Verdict.FAIL and "backlash gap" in bad.advice
    assert judge_gap([], 0.02, 0.5).verdict is Verdict.SKIP


def test_preload_the_bias_must_hold() -> None:
    assert judge_preload({0.05: True, 0.025: True, 0.0125: False}, 0.05).verdict is Verdict.PASS
    assert judge_preload({0.05: False, 0.025: True}, 0.05).verdict is Verdict.FAIL


def test_still_is_about_chatter() -> None:
    q = 2 * math.pi / 16384
    assert still([0.1 + (k % 2) * q for k in range(100)], q)
    assert not still([0.1 + (k % 2) * 10 * q for k in range(100)], q)


def test_jog_limits_refused_before_sending() -> None:
    with pytest.raises(CheckError, match="--torque-limit NM and --envelope-rad"):
        check_jog_limits(PAPER, None, 0.2)
    with pytest.raises(CheckError, match="drive limit"):
        check_jog_limits(PAPER, 0.6, 0.2)
    with pytest.raises(CheckError, match="gravity"):
        check_jog_limits(PAPER, 0.001, 0.2)
    assert check_jog_limits(PAPER, 0.05, 0.2).torque_nm == 0.05


def test_overall_fails_on_any_fail_only() -> None:
    items = [judge_drive(1, 1, 0), judge_drive(2, 0, 0)]  # PASS, WARN
    assert overall(items) is Verdict.PASS
    assert overall([*items, judge_sign(1, -0.04, 0.2)]) is Verdict.FAIL

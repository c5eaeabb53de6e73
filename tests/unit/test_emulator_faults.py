"""Fault schedule and its validation (firmware_sim.faults), no processes."""

from __future__ import annotations

import numpy as np
import pytest

from dadhil.config import FaultConfig
from dadhil.errors import ConfigError
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import DriveFault
from firmware_sim.faults import FaultPlan, parse_fault_option, validate_faults

MESSAGES = tuple(Codec.load().messages)


def test_parse_fault_option_types_and_defaults():
    f = parse_fault_option("drop:message=ENC_POS,probability=0.25,start_s=1")
    assert f == FaultConfig(kind="drop", message="ENC_POS", probability=0.25, start_s=1.0)
    g = parse_fault_option("drive_fault:drive=2,start_s=0.5,fault=OVERTEMP")
    assert (g.drive, g.fault, g.start_s) == (2, "OVERTEMP", 0.5)
    assert parse_fault_option("bus_silence").kind == "bus_silence"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("nonsense:message=ENC_POS", "unknown kind 'nonsense'"),
        ("drop:mesage=ENC_POS", "unknown key 'mesage'"),
        ("drop:message=ENC_POS,probability=lots", "probability = 'lots': expected a number"),
        ("drop:message=ENC_POS,probability=2", "out of range"),
        ("drive_fault:drive=3", "out of range"),
        ("drop:message", "expected key=value"),
    ],
)
def test_parse_fault_option_errors_are_one_line(text, needle):
    with pytest.raises(ConfigError) as info:
        parse_fault_option(text)
    message = str(info.value)
    assert needle in message
    assert message.startswith(f"--fault {text}")
    assert "\n" not in message


@pytest.mark.parametrize(
    ("fault", "needle"),
    [
        (FaultConfig(kind="drop", message="ENC_POSX"), "not in the CAN database"),
        (FaultConfig(kind="drop"), "needs message=NAME"),
        (FaultConfig(kind="counter_freeze", message="DRV1_CMD"), "the emulator only sends"),
        (FaultConfig(kind="drive_fault", fault="CLAMP"), "not a DriveFault bit"),
        (FaultConfig(kind="drive_fault", fault="BOGUS"), "not a DriveFault bit"),
    ],
)
def test_validate_faults_against_the_dbc(fault, needle):
    with pytest.raises(ConfigError, match=needle):
        validate_faults([fault], MESSAGES, "here")


def test_validate_accepts_received_messages_and_fault_names():
    validate_faults(
        [
            FaultConfig(kind="corrupt_crc", message="DRV1_CMD", probability=1.0),
            FaultConfig(kind="delay", message="CTRL_HEARTBEAT", delay_s=0.01),
            FaultConfig(kind="drive_fault", fault="OVERSPEED"),
        ],
        MESSAGES,
        ["a", "b", "c"],
    )


def test_frame_fates_are_seeded_windowed_and_per_message():
    faults = [FaultConfig(kind="drop", message="ENC_POS", probability=0.3, start_s=1.0)]
    a, b = FaultPlan(faults, seed=7), FaultPlan(faults, seed=7)
    other = FaultPlan(faults, seed=8)
    times = [1.0 + 0.001 * i for i in range(2000)]
    fates_a = [a.frame_fate("ENC_POS", s).drop for s in times]
    assert fates_a == [b.frame_fate("ENC_POS", s).drop for s in times]
    assert fates_a != [other.frame_fate("ENC_POS", s).drop for s in times]
    assert 0.25 < sum(fates_a) / len(fates_a) < 0.35
    assert not a.frame_fate("ENC_POS", 0.5).drop  # before the window
    assert not a.frame_fate("DRV1_STATUS", 1.5).drop  # another message
    assert a.counts["dropped"]["ENC_POS"] == sum(fates_a)


def test_adding_a_fault_does_not_change_the_draws_of_another():
    drop = FaultConfig(kind="drop", message="ENC_POS", probability=0.5)
    noise = FaultConfig(kind="encoder_noise", value=0.01)
    alone = FaultPlan([drop], seed=3)
    both = FaultPlan([drop, noise], seed=3)
    for i in range(200):
        s = 0.001 * i
        both.encoder_reading(0.0, s)
        assert alone.frame_fate("ENC_POS", s) == both.frame_fate("ENC_POS", s)


def test_delay_fixed_plus_uniform_jitter_and_corruption():
    plan = FaultPlan(
        [
            FaultConfig(kind="delay", message="DRV1_STATUS", delay_s=0.002, jitter_s=0.001),
            FaultConfig(kind="corrupt_crc", message="DRV1_STATUS", probability=1.0),
        ],
        seed=1,
    )
    delays = [plan.frame_fate("DRV1_STATUS", 0.01 * i).delay_s for i in range(100)]
    assert all(0.002 <= d < 0.003 for d in delays)
    assert len(set(delays)) > 50
    assert plan.frame_fate("DRV1_STATUS", 1.0).corrupt


def test_encoder_stuck_offset_and_noise():
    plan = FaultPlan(
        [
            FaultConfig(kind="encoder_offset", value=0.1, start_s=1.0, duration_s=1.0),
            FaultConfig(kind="encoder_stuck", start_s=3.0, duration_s=0.5),
            FaultConfig(kind="encoder_noise", value=0.01, start_s=5.0, duration_s=1.0),
        ],
        seed=1,
    )
    assert plan.encoder_reading(0.2, 0.5) == 0.2
    assert plan.encoder_reading(0.2, 1.5) == pytest.approx(0.3)
    assert plan.encoder_reading(0.2, 2.0) == 0.2  # window closed
    assert plan.encoder_reading(0.4, 3.0) == 0.4  # stuck at the value it had at the start
    assert plan.encoder_reading(0.9, 3.4) == 0.4
    assert plan.encoder_reading(0.9, 3.5) == 0.9
    noisy = [plan.encoder_reading(0.0, 5.0 + 0.001 * i) for i in range(500)]
    assert 0.007 < float(np.std(noisy)) < 0.013


def test_backlash_growth_silence_counter_freeze_and_drive_faults():
    plan = FaultPlan(
        [
            FaultConfig(kind="backlash_growth", value=0.01, start_s=1.0, duration_s=2.0),
            FaultConfig(kind="bus_silence", start_s=0.5, duration_s=0.1),
            FaultConfig(kind="counter_freeze", message="ENC_POS", start_s=2.0, duration_s=0.1),
            FaultConfig(kind="drive_fault", drive=2, start_s=0.3, fault="OVERTEMP"),
        ],
        seed=0,
    )
    assert plan.backlash_half_gap(0.02, 0.5) == 0.02
    assert plan.backlash_half_gap(0.02, 2.0) == pytest.approx(0.03)
    assert plan.backlash_half_gap(0.02, 10.0) == pytest.approx(0.04)  # stops growing
    assert not plan.silent(0.49) and plan.silent(0.5) and not plan.silent(0.6)
    assert plan.counter_frozen("ENC_POS", 2.05) and not plan.counter_frozen("ENC_POS", 2.1)
    assert not plan.counter_frozen("DRV1_STATUS", 2.05)
    assert plan.drive_faults_due(0.2) == []
    assert plan.drive_faults_due(0.3) == [(2, DriveFault.OVERTEMP)]
    assert plan.drive_faults_due(5.0) == []  # once only
    assert not plan.silent(-1.0)  # before the release nothing is active


def test_window_changes_report_each_opening_and_closing_once():
    plan = FaultPlan(
        [
            FaultConfig(kind="bus_silence", start_s=0.1, duration_s=0.1),
            FaultConfig(kind="drive_fault", start_s=0.1),  # a one-shot event, not a window
        ],
        seed=0,
    )
    assert plan.window_changes(-1.0) == []
    assert plan.window_changes(0.0) == []
    (opened,) = plan.window_changes(0.1)
    assert opened.startswith("fault bus_silence") and opened.endswith(": on")
    assert plan.window_changes(0.15) == []
    (closed,) = plan.window_changes(0.2)
    assert closed.endswith(": off")

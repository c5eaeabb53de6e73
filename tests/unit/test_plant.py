"""Truth plant physics: energy, dead zone, preload, drive limits, determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dadhil.config import DriveConfig, PlantConfig
from firmware_sim.plant import (
    LIMIT_CLAMP,
    LIMIT_SLEW,
    S,
    advance,
    energy,
    initial_state,
    plant_params,
)

LOSSLESS = dict(
    load_viscous_nms=0.0,
    mesh_damping_nms_rad=0.0,
    motor_viscous_nms=0.0,
    preload_friction_s_rad=0.0,
)


def test_energy_conserved_without_friction_and_input():
    """Hanging, small swing through the backlash: the rotors get hit and bounce, elastically."""
    pc = PlantConfig(orientation="hanging", initial_angle_rad=0.05, **LOSSLESS)
    dc = DriveConfig()
    p = plant_params(pc, dc)
    x = initial_state(pc, dc, 0.0)
    rest = p[2]  # potential at the bottom: the signed m g l times cos(0)
    e0 = energy(x, p) - rest
    assert e0 > 1e-4
    drift = 0.0
    for _ in range(10_000):  # 10 s at 10 kHz, 1 ms per call
        advance(x, p, 0.0, 0.0, 0.0, 10)
        drift = max(drift, abs(energy(x, p) - rest - e0) / e0)
    assert x[S.CROSS1] > 0, "the swing must reach the rotors, or this test checks nothing"
    assert drift < 1e-3


def test_friction_dissipates_energy():
    pc = PlantConfig(orientation="hanging", initial_angle_rad=0.05)
    p = plant_params(pc, DriveConfig())
    x = initial_state(pc, DriveConfig(), 0.0)
    e0 = energy(x, p)
    advance(x, p, 0.0, 0.0, 0.0, 20_000)
    assert energy(x, p) < e0 - 1e-5


def _reversal(pc: PlantConfig, torque: float, seconds: float):
    """Single motor drives a load held only by viscous friction; its torque reverses slowly.

    Returns the samples (load angle, motor 1 angle, load velocity) at the plant rate.
    """
    dc = DriveConfig(current_lag_s=0.0)
    p = plant_params(pc, dc)
    x = initial_state(pc, dc, 0.0)
    x[S.THETA_M1] = x[S.THETA] + pc.backlash_half_gap_rad  # touching the positive flank
    x[S.GAP1] = 0.0
    steps = int(seconds / pc.step_s)
    out = np.empty((steps, 3))
    for k in range(steps):
        cmd = torque * math.cos(math.pi * k / steps)  # +T -> -T, slowly
        advance(x, p, cmd, 0.0, 0.0, 1)
        out[k] = (x[S.THETA], x[S.THETA_M1], x[S.OMEGA])
    return out


def test_single_motor_dead_zone_width():
    """A slow torque reversal moves the motor across 2 alpha before the load follows."""
    alpha = 0.02
    pc = PlantConfig(
        mass_kg=0.0,  # no gravity: only friction holds the load where the motor left it
        initial_angle_rad=0.0,
        backlash_half_gap_rad=alpha,
        load_viscous_nms=0.5,
        motor_viscous_nms=0.01,  # heavy friction on both sides: a quasi-static reversal
    )
    out = _reversal(pc, torque=0.01, seconds=4.0)
    load, motor, speed = out[:, 0], out[:, 1], out[:, 2]
    delta = motor - load
    released = int(np.flatnonzero(delta >= alpha)[-1])  # last instant on the positive flank
    assert load[-1] < load[released] - 0.01, "the reversal must drive the load back"
    # Friction alone cannot reverse the load: it moves back only once the mesh pushes it.
    driven = released + int(np.argmax(speed[released:] < -1e-4))
    assert driven > released
    dead_band = delta[released] - delta[driven]
    assert dead_band == pytest.approx(2 * alpha, rel=0.05)
    # While the motor crossed the gap the load only coasted to rest (moved forward).
    assert np.all(speed[released:driven] > -1e-4)
    # Without a gap the load turns round with the motor.
    stiff = _reversal(dataclasses.replace(pc, backlash_half_gap_rad=0.0), 0.01, 4.0)
    d0 = stiff[:, 1] - stiff[:, 0]
    rel0 = int(np.flatnonzero(d0 >= 0.0)[-1])
    drv0 = rel0 + int(np.argmax(stiff[rel0:, 2] < -1e-4))
    assert d0[rel0] - d0[drv0] < 0.05 * 2 * alpha


def _sweep(pc: PlantConfig, dual: bool, bias: float, amplitude: float) -> np.ndarray:
    dc = DriveConfig()
    p = plant_params(pc, dc)
    x = initial_state(pc, dc, bias if dual else 0.0)
    if not dual:
        x[S.THETA_M1] = x[S.THETA] + pc.backlash_half_gap_rad
        x[S.GAP1] = 0.0
    for k in range(4000):  # 4 s, commands at 1 kHz
        u = amplitude * math.sin(2 * math.pi * 1.0 * k / 1000.0)
        if dual:
            advance(x, p, bias + max(u, 0.0), bias + max(-u, 0.0), 0.0, 10)
        else:
            advance(x, p, u, 0.0, 0.0, 10)
    return x


def test_preload_keeps_mesh_closed_below_bias():
    pc = PlantConfig(orientation="hanging", initial_angle_rad=0.0)
    bias = 0.05
    x_dual = _sweep(pc, dual=True, bias=bias, amplitude=0.8 * bias)
    assert x_dual[S.CROSS1] == 0 and x_dual[S.CROSS2] == 0
    assert x_dual[S.GAP1] == 0 and x_dual[S.GAP2] == 0
    # The same reversing torque from one motor opens its gap at every reversal.
    x_single = _sweep(pc, dual=False, bias=bias, amplitude=0.8 * bias)
    assert x_single[S.CROSS1] >= 4


def test_mirrored_second_motor_pushes_load_negative():
    pc = PlantConfig(mass_kg=0.0, initial_angle_rad=0.0)
    dc = DriveConfig()
    p = plant_params(pc, dc)
    x = initial_state(pc, dc, 0.0)
    advance(x, p, 0.0, 0.1, 0.0, 3000)
    assert x[S.THETA] < -0.01
    x = initial_state(pc, dc, 0.0)
    advance(x, p, 0.1, 0.0, 0.0, 3000)
    assert x[S.THETA] > 0.01


def test_drive_clamp_slew_and_lag():
    pc = PlantConfig()
    dc = DriveConfig(torque_limit_nm=0.5, slew_limit_nm_s=2000.0, current_lag_s=5e-4)
    p = plant_params(pc, dc)
    x = initial_state(pc, dc, 0.0)
    advance(x, p, 5.0, 0.0, 0.0, 1)
    assert int(x[S.LIMIT1]) == LIMIT_CLAMP | LIMIT_SLEW
    assert x[S.SP1] == pytest.approx(2000.0 * 1e-4)  # one slew step
    assert 0.0 < x[S.TAU1] < x[S.SP1]  # the current loop lags
    advance(x, p, 5.0, 0.0, 0.0, 100)
    assert x[S.SP1] == pytest.approx(0.5)  # clamped
    assert x[S.TAU1] == pytest.approx(0.5, rel=1e-3)
    advance(x, p, 0.3, 0.0, 0.0, 10)
    assert int(x[S.LIMIT1]) == 0 or int(x[S.LIMIT1]) == LIMIT_SLEW
    assert int(x[S.LIMIT2]) == 0


def test_gravity_sign_by_orientation():
    for orientation, sign in (("inverted", 1.0), ("hanging", -1.0)):
        pc = PlantConfig(orientation=orientation, initial_angle_rad=0.1)
        p = plant_params(pc, DriveConfig())
        x = initial_state(pc, DriveConfig(), 0.0)
        advance(x, p, 0.0, 0.0, 0.0, 100)
        assert math.copysign(1.0, x[S.OMEGA]) == sign


def test_step_is_deterministic():
    pc = PlantConfig()
    dc = DriveConfig()
    p = plant_params(pc, dc)
    runs = []
    for _ in range(2):
        x = initial_state(pc, dc, 0.05)
        for k in range(500):
            advance(x, p, 0.05 + 0.01 * math.sin(k / 30), 0.05, 0.01, 10)
        runs.append(x.copy())
    assert np.array_equal(runs[0], runs[1])


def test_preloaded_initial_state_is_static_equilibrium():
    pc = dataclasses.replace(PlantConfig(), mass_kg=0.0)
    dc = DriveConfig()
    p = plant_params(pc, dc)
    x = initial_state(pc, dc, 0.05)
    x0 = x.copy()
    advance(x, p, 0.05, 0.05, 0.0, 1000)
    assert abs(x[S.THETA] - x0[S.THETA]) < 1e-9
    assert abs((x[S.THETA_M1] - x[S.THETA]) - (x0[S.THETA_M1] - x0[S.THETA])) < 1e-9


def test_holding_brake_lets_drives_preload_the_gear():
    from firmware_sim.plant import P

    pc = PlantConfig(initial_angle_rad=0.1)  # inverted: would fall without the brake
    dc = DriveConfig()
    p = plant_params(pc, dc)
    p[P.HOLD] = 1.0
    x = initial_state(pc, dc, 0.0)
    advance(x, p, 0.05, 0.05, 0.0, 5000)  # 0.5 s of preload against the held load
    assert x[S.THETA] == 0.1 and x[S.OMEGA] == 0.0
    ref = initial_state(pc, dc, 0.05)  # the static preloaded state the simulation starts in
    assert x[S.THETA_M1] == pytest.approx(ref[S.THETA_M1], abs=1e-6)
    assert x[S.THETA_M2] == pytest.approx(ref[S.THETA_M2], abs=1e-6)
    p[P.HOLD] = 0.0
    advance(x, p, 0.05, 0.05, 0.0, 1000)
    assert x[S.THETA] > 0.1  # released: gravity takes over

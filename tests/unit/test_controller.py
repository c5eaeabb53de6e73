"""The pure controller: allocation, saturation, missing readings, Kalman hand-over."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dadhil.config import load_scenario
from dadhil.control.controller import Allocation, Reference, RegulatorController, build_controller
from dadhil.protocol.encoder import counts_to_rad, quantize


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


@pytest.mark.parametrize("u", [-0.3, -0.01, 0.0, 0.02, 0.4])
def test_dual_allocation_keeps_preload(u):
    a = Allocation(dual=True, bias=0.05, u_max=0.45)
    t1, t2 = a.split(u)
    assert t1 - t2 == pytest.approx(u)
    assert min(t1, t2) == pytest.approx(0.05)


def test_single_allocation_is_signed_motor_one():
    a = Allocation(dual=False, bias=0.05, u_max=0.5)
    assert a.split(-0.2) == (-0.2, 0.0)


def test_command_saturates_within_drive_clamp(paper):
    ctrl = build_controller(paper)
    for k in range(5):
        tau1, tau2 = ctrl.step(k * 1e-3, quantize(1.0, 16384))  # far off: saturate
        assert max(tau1, tau2) <= paper.drive.torque_limit_nm + 1e-12
        assert min(tau1, tau2) == pytest.approx(paper.controller.bias_nm)
    assert abs(ctrl.u) == pytest.approx(paper.drive.torque_limit_nm - paper.controller.bias_nm)


def test_missing_reading_predicts_only(paper):
    ctrl = build_controller(paper)
    assert isinstance(ctrl, RegulatorController)
    for k in range(50):
        ctrl.step(k * 1e-3, quantize(0.1, 16384))
    before = np.array(ctrl.z)
    u_prev = ctrl._u_prev
    ctrl.step(0.050, None)
    obs = ctrl.design.observer
    # Without a reading the estimate is the model prediction alone: no correction applied.
    expected = obs.Az @ before + obs.B0[:, 0] * ctrl.u + obs.B1[:, 0] * u_prev
    np.testing.assert_allclose(ctrl.z, expected, rtol=1e-12, atol=1e-15)
    # With a reading far from the prediction, the correction moves the estimate.
    z_pred = np.array(ctrl.z)
    u_prev = ctrl._u_prev
    ctrl.step(0.051, quantize(0.3, 16384))
    uncorrected = obs.Az @ z_pred + obs.B0[:, 0] * ctrl.u + obs.B1[:, 0] * u_prev
    assert np.abs(np.array(ctrl.z) - uncorrected).max() > 1e-3


def test_kalman_hands_over_to_steady_state_and_back(paper):
    sc = paper.with_controller(observer="kalman")
    ctrl = build_controller(sc)
    assert isinstance(ctrl, RegulatorController)
    theta = 0.1
    k = 0
    while ctrl.kalman_converged_at is None and k < 20000:
        ctrl.step(k * 1e-3, quantize(theta, 16384))
        k += 1
    assert ctrl.kalman_converged_at is not None, "covariance never converged"
    assert ctrl._fast
    ctrl.step(k * 1e-3, None)  # a missing frame: back to the covariance form
    assert not ctrl._fast
    assert ctrl._kf is not None
    assert np.trace(ctrl._kf.P) > np.trace(ctrl.design.observer.P_prior)


def test_same_input_same_output(paper):
    a, b = build_controller(paper), build_controller(paper)
    for k in range(200):
        c = quantize(0.1 * math.cos(k / 50), 16384)
        assert a.step(k * 1e-3, c) == b.step(k * 1e-3, c)


def test_reference_shapes(paper):
    r = Reference(paper.reference)
    assert r(0.5) == pytest.approx((0.5, 0.0), abs=1e-12)  # sin peak at a quarter period
    step = Reference(load_scenario("step").reference)
    assert step(1.0) == (0.3, 0.0)


def test_counts_round_trip_to_cell_middle():
    for theta in (-1.0, -1e-5, 0.0, 0.3, 3.0):
        c = quantize(theta, 16384)
        assert abs(counts_to_rad(c, 16384) - theta) <= math.pi / 16384 + 1e-15


def test_coast_predicts_with_the_held_command(paper):
    ctrl = build_controller(paper)
    assert isinstance(ctrl, RegulatorController)
    for k in range(30):
        ctrl.step(k * 1e-3, quantize(0.1, 16384))
    z, u = np.array(ctrl.z), ctrl.u
    ctrl.coast(0.030)
    obs = ctrl.design.observer
    expected = obs.Az @ z + (obs.B0[:, 0] + obs.B1[:, 0]) * u
    np.testing.assert_allclose(ctrl.z, expected, rtol=1e-12, atol=1e-15)
    assert ctrl.u == u

"""Closed-loop simulation: the issue's targets, honest baselines, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dadhil.app.sim import load_torque_schedule, simulate
from dadhil.config import load_scenario
from dadhil.control.design import rigid_model


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


@pytest.fixture(scope="module")
def dual(paper):
    return simulate(paper.with_controller(drive="dual", observer="luenberger"))


@pytest.fixture(scope="module")
def single(paper):
    return simulate(paper.with_controller(drive="single", observer="luenberger"))


def test_paper_dual_observer_meets_targets(dual):
    m = dual.metrics
    assert m["rmse_rad"] <= 0.008
    assert m["rmse_steady_rad"] <= 0.001
    assert m["settling_time_s"] is not None and m["settling_time_s"] <= 0.25
    assert m["recovery_time_s"] is not None and m["recovery_time_s"] <= 0.1
    assert m["gap_crossings"] == 0


def test_best_design_is_faster_and_still_closed(paper):
    m = simulate(paper.with_controller(**paper.best)).metrics
    assert m["settling_time_s"] is not None and m["settling_time_s"] <= 0.1
    assert m["rmse_steady_rad"] <= 0.0005
    assert m["gap_crossings"] == 0


def test_single_motor_shows_backlash(dual, single):
    assert single.metrics["gap_crossings"] > 0
    assert single.metrics["rmse_steady_rad"] > 1.3 * dual.metrics["rmse_steady_rad"]


def test_observer_removes_load_and_gravity_offset(paper, dual):
    none = simulate(paper.with_controller(observer="none"))
    assert none.metrics["rmse_steady_rad"] > 10 * dual.metrics["rmse_steady_rad"]
    # The estimate follows the lumped disturbance of the paper's model: gravity plus the
    # unknown load, as an acceleration of the rigid design inertia.
    rig = rigid_model(paper.plant, 2)
    d_true = (rig.gravity * np.sin(dual.theta) + load_torque_schedule(paper, dual.t)) / rig.inertia
    mask = (dual.t > 0.5) & ~((dual.t >= 5.0) & (dual.t < 5.1))
    err = dual.disturbance - d_true
    assert np.sqrt(np.mean(err[mask] ** 2)) < 0.05 * np.abs(d_true).max()


def test_same_seed_same_trajectory(paper):
    noisy = dataclasses.replace(
        paper,
        duration_s=1.0,
        encoder=dataclasses.replace(paper.encoder, noise_rad=2e-4),
    )
    a = simulate(noisy)
    b = simulate(noisy)
    assert np.array_equal(a.theta, b.theta) and np.array_equal(a.u, b.u)
    c = simulate(dataclasses.replace(noisy, seed=noisy.seed + 1))
    assert not np.array_equal(a.theta, c.theta)


def test_command_delay_is_applied(paper):
    short = dataclasses.replace(paper, duration_s=0.5)
    late = dataclasses.replace(short, loop=dataclasses.replace(short.loop, command_delay_s=0.0005))
    a, b = simulate(short), simulate(late)
    assert not np.array_equal(a.theta, b.theta)


@pytest.mark.parametrize("name", ["step", "hanging"])
def test_other_scenarios_settle(name):
    sc = load_scenario(name)
    m = simulate(sc).metrics
    assert m["settling_time_s"] is not None and m["settling_time_s"] < 0.5
    assert m["recovery_time_s"] is not None
    assert m["gap_crossings"] == 0

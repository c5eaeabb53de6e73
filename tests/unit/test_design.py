"""Design math: Francis equations, pole placement, observers, and the failure modes."""

from __future__ import annotations

import numpy as np
import pytest

from dadhil.config import load_scenario
from dadhil.control.design import (
    delay_augmented,
    design_model,
    design_pid,
    design_regulator,
    discretize,
    observer_design,
    solve_francis,
)
from dadhil.errors import DesignError


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


@pytest.mark.parametrize("model", ["paper", "linearized"])
@pytest.mark.parametrize("name", ["paper", "step", "hanging"])
def test_francis_residual_continuous_and_discrete(name, model):
    sc = load_scenario(name).with_controller(model=model)
    d = design_regulator(sc)
    m = d.model
    fc = d.francis_continuous
    res_c = max(
        np.abs(fc.Pi @ m.S - m.A @ fc.Pi - m.B @ fc.Gamma - m.P).max(),
        np.abs(m.C @ fc.Pi + m.Q).max(),
    )
    assert res_c < 1e-9
    assert fc.residual < 1e-9
    Aa, Ba, Pa, Ca = delay_augmented(d.discrete, m.C)
    fd = d.francis
    res_d = max(
        np.abs(fd.Pi @ d.discrete.Sd - Aa @ fd.Pi - Ba @ fd.Gamma - Pa).max(),
        np.abs(Ca @ fd.Pi + m.Q).max(),
    )
    assert res_d < 1e-9


def test_francis_matches_hand_solution(paper):
    """For x1' = x2, x2' = d - b x2 + c u and a sine: x = [r, r'], u = (r'' + b r' - d)/c."""
    m = design_model(paper)
    f = solve_francis(m.A, m.B, m.P, m.C, m.Q, m.S)
    b, c = -m.A[1, 1], m.B[1, 0]
    w2 = -m.S[1, 0]
    np.testing.assert_allclose(f.Pi, [[1, 0, 0, 0], [0, 1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(f.Gamma, [[-w2 / c, b / c, -1 / c, 0]], rtol=1e-9, atol=1e-12)


def test_francis_refuses_resonant_exosystem():
    # x' = -x + u, y = x - u... use a plant with a zero at s = 0 and a constant reference.
    A = np.array([[0.0, 1.0], [-2.0, -3.0]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[0.0, 1.0]])  # y = x2: transmission zero at s = 0
    S = np.array([[0.0]])
    P = np.zeros((2, 1))
    Q = np.array([[-1.0]])
    with pytest.raises(DesignError, match="transmission zero"):
        solve_francis(A, B, P, C, Q, S)


def test_francis_checks_shapes():
    with pytest.raises(DesignError, match="shape"):
        solve_francis(
            np.eye(2),
            np.ones((2, 1)),
            np.zeros((3, 4)),
            np.ones((1, 2)),
            np.zeros((1, 4)),
            np.eye(4),
        )


def test_regulator_poles_where_placed(paper):
    d = design_regulator(paper)
    T = paper.period_s
    c = paper.controller
    want = np.exp(np.array([*c.regulator_poles, c.delay_pole]) * T)
    Aa, Ba, _, _ = delay_augmented(d.discrete, d.model.C)
    got = np.linalg.eigvals(Aa + Ba @ d.K)
    np.testing.assert_allclose(np.sort(got.real), np.sort(want), rtol=1e-8, atol=1e-10)
    assert np.max(np.abs(got.imag)) < 1e-8


@pytest.mark.parametrize("kind", ["luenberger", "none"])
def test_observer_poles_where_placed(paper, kind):
    obs = observer_design(design_model(paper), paper, kind)
    poles = paper.controller.observer_poles[: obs.Az.shape[0]]
    want = np.sort(np.exp(np.array(poles) * paper.period_s))
    got = np.linalg.eigvals(obs.Az - obs.L @ obs.Cz @ obs.Az)
    np.testing.assert_allclose(np.sort(got.real), want, rtol=1e-8)


def test_kalman_gain_is_steady_state_of_riccati(paper):
    sc = paper.with_controller(observer="kalman")
    obs = observer_design(design_model(sc), sc)
    A, C, P = obs.Az, obs.Cz, obs.P_prior
    # P solves the DARE: P = A (P - P C' (C P C' + R)^-1 C P) A' + Qd.
    S = float((C @ P @ C.T)[0, 0] + obs.R)
    P_post = P - P @ C.T @ C @ P / S
    np.testing.assert_allclose(A @ P_post @ A.T + obs.Qd, P, rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(obs.L, P @ C.T / S, rtol=1e-12)
    assert np.max(np.abs(obs.poles_z)) < 1.0
    # R is the encoder's quantization variance.
    q = 2 * np.pi / sc.encoder.counts_per_rev
    assert pytest.approx(q * q / 12) == obs.R


def test_observer_error_converges_on_linear_model(paper):
    """Simulate the discrete design model itself with a ramping disturbance: the error dies."""
    obs = observer_design(design_model(paper), paper, "luenberger")
    rng = np.random.default_rng(3)
    z = np.array([0.1, 0.0, 2.0, 0.5])  # true [theta, omega, d, d']
    zp = np.zeros(4)  # observer prediction, deliberately wrong
    u_prev = 0.0
    errs = []
    for _k in range(400):
        y = z[0]
        zc = zp + obs.L[:, 0] * (y - zp[0])
        errs.append(np.abs(zc - z).max())
        u = float(rng.normal(0, 0.05))
        z = obs.Az @ z + obs.B0[:, 0] * u + obs.B1[:, 0] * u_prev
        zp = obs.Az @ zc + obs.B0[:, 0] * u + obs.B1[:, 0] * u_prev
        u_prev = u
    assert errs[0] > 0.1
    assert errs[-1] < 1e-6 * errs[0]


def test_discretize_delay_splits_input(paper):
    m = design_model(paper)
    T = paper.period_s
    full = discretize(m.A, m.B, m.P, m.S, T, 0.0)
    half = discretize(m.A, m.B, m.P, m.S, T, T / 2)
    whole = discretize(m.A, m.B, m.P, m.S, T, T)
    # The two parts of a delayed step add up to the undelayed ZOH input.
    np.testing.assert_allclose(half.B0 + half.B1, full.B0, rtol=1e-12)
    np.testing.assert_allclose(whole.B1, full.B0, rtol=1e-12)
    assert np.all(whole.B0 == 0)
    with pytest.raises(DesignError, match="delay"):
        discretize(m.A, m.B, m.P, m.S, T, 2 * T)


def test_unstabilizable_design_is_refused(paper, monkeypatch):
    import dadhil.control.design as design

    real = design.design_model

    def no_input(sc):
        m = real(sc)
        return design.DesignModel(m.A, np.zeros_like(m.B), m.C, m.P, m.Q, m.S)

    monkeypatch.setattr(design, "design_model", no_input)
    with pytest.raises(DesignError, match="not stabilizable"):
        design.design_regulator(paper)


def test_unobservable_observer_is_refused(paper):
    m = design_model(paper)
    blind = type(m)(m.A, m.B, np.zeros_like(m.C), m.P, m.Q, m.S)
    with pytest.raises(DesignError, match="not observable"):
        observer_design(blind, paper, "luenberger")


def test_pid_rule_places_rigid_poles(paper):
    g = design_pid(paper)
    from dadhil.control.design import rigid_model

    rig = rigid_model(paper.plant, 2)
    b = rig.viscous + rig.preload_friction * rig.gear_ratio * paper.controller.bias_nm
    N = rig.gear_ratio
    poly = [rig.inertia, b + N * g.kd, N * g.kp - rig.gravity, N * g.ki]
    roots = np.roots(poly)
    np.testing.assert_allclose(roots.real, -g.bandwidth, rtol=1e-3)
    assert g.bandwidth == pytest.approx(min(abs(p) for p in paper.controller.regulator_poles))


def test_lqr_gain_is_stabilizing_and_optimal(paper):
    import control

    sc = paper.with_controller(gain_design="lqr", lqr_state_weights=(1e4, 1.0))
    d = design_regulator(sc)
    Aa, Ba, _, _ = delay_augmented(d.discrete, d.model.C)
    assert np.max(np.abs(np.linalg.eigvals(Aa + Ba @ d.K))) < 1.0
    K_ref, _, _ = control.dlqr(Aa, Ba, np.diag([1e4, 1.0, 0.0]), np.array([[1.0]]))
    np.testing.assert_allclose(d.K, -np.asarray(K_ref), rtol=1e-9)

"""Controller and observer design: the paper's method made exact in discrete time.

Pure functions: matrices in, matrices out, no clock and no I/O.

Design model (docs/design.md §3.1), x = [theta, theta'], u the net motor-side
torque (N m), w = [r, r', d, d'] the exosystem state::

    x' = A x + B u + P w          A = [[0, 1], [a, -b]],  B = [0, c]^T
    w' = S w                      S = blockdiag(S_r, S_d)
    e  = C x + Q w                C = [1, 0],  Q = [-1, 0, 0, 0]

with ``b = (B_L + k_g tau_g) / J``, ``c = N / J`` and ``a = 0`` when gravity is
lumped into the disturbance d as in the paper (``model = "paper"``), or
``a = +/- m g l / J`` when the linearized gravity is kept in A
(``model = "linearized"``). P adds d to x2'.

Output regulation (Francis equations) with Pi (n x q) and Gamma (m x q)::

    Pi S = A Pi + B Gamma + P
    0    = C Pi + Q
    u    = K (x - Pi w) + Gamma w,   A + B K stable.

:func:`solve_francis` solves them as one linear system in Kronecker form and
checks the residual. The same algebra holds in discrete time with
(A_d, B_d, P_d, S_d) in place of (A, B, P, S); :func:`discretize` builds those
exactly (zero-order hold on u, exact exosystem propagation for w) and appends
the command delay tau (0 < tau <= T) as the state u[k-1]::

    x[k+1] = A_d x[k] + B_1 u[k-1] + B_0 u[k] + P_d w[k]
    B_0 = int_0^{T - tau} e^{A s} ds B,   B_1 = e^{A (T - tau)} int_0^{tau} e^{A s} ds B.

The observer (the paper's eq. 19) runs on z = [x; d; d'] with the same delay
model, in current-estimator form: the gain L corrects the prediction with the
encoder reading of the same cycle, so its error dynamics are
``A_z - L C_z A_z``. L comes from pole placement (Luenberger) or from the
steady-state Kalman design (:func:`control.dlqe`) with the encoder quantization
variance q^2/12 as R.

The paper states its solvability condition on S loosely; the condition used here
is the standard one: (A, B) stabilizable and no eigenvalue of S a transmission
zero of (A, B, C). Each failure raises :class:`~dadhil.errors.DesignError`
naming the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from dadhil.config import ControllerConfig, PlantConfig, ReferenceConfig, Scenario
from dadhil.errors import DesignError
from dadhil.protocol.encoder import quantization_variance

Matrix = NDArray[Any]


@dataclass(frozen=True)
class RigidModel:
    """Rigid-body numbers a designer reads off the rig's data sheet (load side)."""

    inertia: float  # pendulum plus engaged rotors, kg m^2
    viscous: float  # N m s/rad, without the preload friction
    gravity: float  # signed m g l: positive inverted (destabilising), negative hanging
    gear_ratio: float
    preload_friction: float  # k_g, s/rad


def rigid_model(plant: PlantConfig, motors_engaged: int) -> RigidModel:
    """Rigid approximation of the rig with the gear closed and ``motors_engaged`` rotors."""
    n = plant.gear_ratio
    mgl = plant.mass_kg * plant.gravity_m_s2 * plant.com_distance_m
    return RigidModel(
        inertia=plant.load_inertia_kg_m2
        + plant.mass_kg * plant.com_distance_m**2
        + motors_engaged * plant.motor_inertia_kg_m2 * n * n,
        viscous=plant.load_viscous_nms + motors_engaged * plant.motor_viscous_nms * n * n,
        gravity=mgl if plant.orientation == "inverted" else -mgl,
        gear_ratio=n,
        preload_friction=plant.preload_friction_s_rad,
    )


@dataclass(frozen=True)
class DesignModel:
    """Continuous-time design model; shapes A (2,2) B (2,1) C (1,2) P (2,4) Q (1,4) S (4,4)."""

    A: Matrix
    B: Matrix
    C: Matrix
    P: Matrix
    Q: Matrix
    S: Matrix


def exosystem(reference: ReferenceConfig) -> Matrix:
    """S = blockdiag(S_r, S_d) for w = [r, r', d, d'].

    S_r is a harmonic oscillator at the reference frequency for a sine, and a
    double integrator otherwise (steps and constants); the disturbance model
    S_d is a double integrator (d may ramp), as in the paper.
    """
    omega = 2.0 * math.pi * reference.frequency_hz if reference.kind == "sine" else 0.0
    s_r = np.array([[0.0, 1.0], [-(omega**2), 0.0]])
    s_d = np.array([[0.0, 1.0], [0.0, 0.0]])
    return np.asarray(scipy.linalg.block_diag(s_r, s_d), dtype=float)


def design_model(scenario: Scenario) -> DesignModel:
    """The paper's design model for the scenario's plant, drive mode and reference."""
    ctrl = scenario.controller
    dual = ctrl.drive == "dual"
    rigid = rigid_model(scenario.plant, motors_engaged=2 if dual else 1)
    preload = rigid.gear_ratio * ctrl.bias_nm if dual else 0.0  # tau_g, load side
    b = (rigid.viscous + rigid.preload_friction * preload) / rigid.inertia
    c = rigid.gear_ratio / rigid.inertia
    a = rigid.gravity / rigid.inertia if ctrl.model == "linearized" else 0.0
    return DesignModel(
        A=np.array([[0.0, 1.0], [a, -b]]),
        B=np.array([[0.0], [c]]),
        C=np.array([[1.0, 0.0]]),
        P=np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]),
        Q=np.array([[-1.0, 0.0, 0.0, 0.0]]),
        S=exosystem(scenario.reference),
    )


def _check_shapes(**mats: tuple[Matrix, tuple[int | None, int | None]]) -> None:
    for name, (mat, shape) in mats.items():
        if mat.ndim != 2 or any(
            want is not None and got != want for got, want in zip(mat.shape, shape, strict=True)
        ):
            raise DesignError(f"{name} has shape {mat.shape}, expected {shape}")


def transmission_zeros(A: Matrix, B: Matrix, C: Matrix) -> NDArray[Any]:
    """Finite invariant zeros of (A, B, C, 0): where the Rosenbrock pencil drops rank."""
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    if m != p:
        raise DesignError("transmission zeros need a square system (as many inputs as outputs)")
    top = np.hstack([A, B])
    bottom = np.hstack([C, np.zeros((p, m))])
    pencil_a = np.vstack([top, bottom])
    pencil_e = scipy.linalg.block_diag(np.eye(n), np.zeros((p, m)))
    vals = scipy.linalg.eigvals(pencil_a, pencil_e)
    return np.asarray(vals[np.isfinite(vals)])


@dataclass(frozen=True)
class FrancisSolution:
    Pi: Matrix  # (n, q)
    Gamma: Matrix  # (m, q)
    residual: float  # max abs of both equations' residuals


def solve_francis(
    A: Matrix, B: Matrix, P: Matrix, C: Matrix, Q: Matrix, S: Matrix
) -> FrancisSolution:
    """Solve Pi S = A Pi + B Gamma + P, 0 = C Pi + Q for Pi (n, q) and Gamma (m, q).

    Shapes: A (n, n), B (n, m), P (n, q), C (p, n), Q (p, q), S (q, q), with
    p = m (as many regulated outputs as inputs). With column-major vec::

        [S^T (x) I_n - I_q (x) A,  -I_q (x) B] [vec Pi   ]   [ vec P]
        [I_q (x) C,                 0        ] [vec Gamma] = [-vec Q]

    Works unchanged for the discrete-time equations. Raises DesignError when
    an eigenvalue of S is a transmission zero of (A, B, C) (the system is
    singular) or when the residual exceeds 1e-9 relative to the data.
    """
    A, B, P, C, Q, S = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (A, B, P, C, Q, S))
    n, m = B.shape
    q = S.shape[0]
    p = C.shape[0]
    _check_shapes(
        A=(A, (n, n)), B=(B, (n, m)), P=(P, (n, q)), C=(C, (p, n)), Q=(Q, (p, q)), S=(S, (q, q))
    )
    if p != m:
        raise DesignError(f"Francis equations need as many inputs as outputs (m={m}, p={p})")
    eye_n, eye_q = np.eye(n), np.eye(q)
    top = np.hstack([np.kron(S.T, eye_n) - np.kron(eye_q, A), -np.kron(eye_q, B)])
    bottom = np.hstack([np.kron(eye_q, C), np.zeros((p * q, m * q))])
    lhs = np.vstack([top, bottom])
    rhs = np.concatenate([P.flatten(order="F"), -Q.flatten(order="F")])
    if np.linalg.cond(lhs) > 1e12:
        zeros = transmission_zeros(A, B, C)
        eig_s = np.linalg.eigvals(S)
        clash = [z for z in zeros if np.min(np.abs(eig_s - z)) < 1e-6 * max(1.0, abs(z))]
        where = f" at {clash[0]:.4g}" if clash else ""
        raise DesignError(
            f"Francis equations have no unique solution: an eigenvalue of S is a "
            f"transmission zero of (A, B, C){where} (S resonant with a zero)"
        )
    sol = np.linalg.solve(lhs, rhs)
    Pi = sol[: n * q].reshape((n, q), order="F")
    Gamma = sol[n * q :].reshape((m, q), order="F")
    res1 = Pi @ S - A @ Pi - B @ Gamma - P
    res2 = C @ Pi + Q
    residual = float(max(np.max(np.abs(res1)), np.max(np.abs(res2))))
    scale = max(1.0, float(np.max(np.abs(lhs))), float(np.max(np.abs(rhs))))
    if residual > 1e-9 * scale:
        raise DesignError(f"Francis equations solved with residual {residual:.3g} (too large)")
    return FrancisSolution(Pi=Pi, Gamma=Gamma, residual=residual)


def _zoh_input(A: Matrix, B: Matrix, t: float) -> Matrix:
    """int_0^t e^{A s} ds B, by the matrix exponential of [[A, B], [0, 0]]."""
    n, m = B.shape
    if t <= 0.0:
        return np.zeros((n, m))
    big = np.zeros((n + m, n + m))
    big[:n, :n] = A
    big[:n, n:] = B
    return np.asarray(scipy.linalg.expm(big * t)[:n, n:])


@dataclass(frozen=True)
class DiscreteModel:
    """Exact discretization at period T with command delay tau.

    ``Ad`` (n,n), ``B0`` (n,1) acting through u[k], ``B1`` (n,1) through u[k-1],
    ``Pd`` (n,q) exosystem input over one period, ``Sd = expm(S T)``.
    """

    Ad: Matrix
    B0: Matrix
    B1: Matrix
    Pd: Matrix
    Sd: Matrix
    period: float
    delay: float


def discretize(
    A: Matrix, B: Matrix, P: Matrix, S: Matrix, period: float, delay: float
) -> DiscreteModel:
    """Discretize x' = A x + B u(t - tau) + P w, w' = S w at period T (0 <= tau <= T)."""
    if not 0.0 <= delay <= period * (1 + 1e-12):
        raise DesignError(f"command delay {delay:g} s must lie in [0, T = {period:g} s]")
    delay = min(delay, period)
    n, q = A.shape[0], S.shape[0]
    big = np.zeros((n + q, n + q))
    big[:n, :n] = A
    big[:n, n:] = P
    big[n:, n:] = S
    exp_big = scipy.linalg.expm(big * period)
    Ad = exp_big[:n, :n]
    Pd = exp_big[:n, n:]
    Sd = exp_big[n:, n:]
    B0 = _zoh_input(A, B, period - delay)
    B1 = scipy.linalg.expm(A * (period - delay)) @ _zoh_input(A, B, delay)
    return DiscreteModel(Ad=Ad, B0=B0, B1=B1, Pd=Pd, Sd=Sd, period=period, delay=delay)


def _has_delay_state(dm: DiscreteModel) -> bool:
    return bool(np.any(dm.B1 != 0.0))


def delay_augmented(dm: DiscreteModel, C: Matrix) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """(A_a, B_a, P_a, C_a) of the state xi = [x; u[k-1]] (or x alone without a delay)."""
    n = dm.Ad.shape[0]
    if not _has_delay_state(dm):
        return dm.Ad, dm.B0, dm.Pd, C
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = dm.Ad
    Aa[:n, n:] = dm.B1
    Ba = np.vstack([dm.B0, [[1.0]]])
    Pa = np.vstack([dm.Pd, np.zeros((1, dm.Pd.shape[1]))])
    Ca = np.hstack([C, [[0.0]]])
    return Aa, Ba, Pa, Ca


def _stabilizable(A: Matrix, B: Matrix) -> bool:
    """PBH test on the modes outside the unit circle (discrete time)."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if abs(lam) >= 1.0 - 1e-12:
            rank = np.linalg.matrix_rank(np.hstack([lam * np.eye(n) - A, B]), tol=1e-9)
            if rank < n:
                return False
    return True


def _observable(A: Matrix, C: Matrix) -> bool:
    obs = control.obsv(A, C)
    return bool(np.linalg.matrix_rank(obs, tol=1e-12 * max(1.0, np.max(np.abs(obs)))) == A.shape[0])


def _place(A: Matrix, B: Matrix, poles: NDArray[Any], what: str) -> Matrix:
    try:
        return np.asarray(control.place(A, B, poles), dtype=float)
    except Exception as exc:  # python-control raises ValueError and friends
        raise DesignError(f"{what} pole placement failed: {exc}") from None


@dataclass(frozen=True)
class ObserverDesign:
    """Discrete current-estimator on z: predict with (Az, B0, B1), correct with L.

    Each cycle: ``z = z_pred + L (y - Cz z_pred)`` (skipped without a reading),
    then ``z_pred = Az z + B0 u[k] + B1 u[k-1]``. Error dynamics
    ``Az - L Cz Az``; ``poles_z`` are their eigenvalues.
    """

    kind: str  # luenberger | kalman | none (estimator without disturbance states)
    Az: Matrix
    B0: Matrix
    B1: Matrix
    Cz: Matrix
    L: Matrix
    poles_z: NDArray[Any]
    Qd: Matrix | None = None  # Kalman: discrete process noise covariance
    R: float | None = None  # Kalman: measurement variance, rad^2
    P_prior: Matrix | None = None  # Kalman: steady-state a priori covariance

    @property
    def has_disturbance(self) -> bool:
        return self.Az.shape[0] == 4


@dataclass(frozen=True)
class RegulatorDesign:
    """Everything the regulator needs at run time, with the design data to check it."""

    model: DesignModel
    discrete: DiscreteModel
    francis: FrancisSolution  # discrete, on the delay-augmented state
    francis_continuous: FrancisSolution
    K: Matrix  # (1, n_a), u = K (xi - Pi w) + Gamma w
    poles_z: NDArray[Any]  # eig(A_a + B_a K)
    observer: ObserverDesign
    u_max: float  # net torque the allocation can deliver, N m (motor side)
    period: float


def regulator_gain(
    Aa: Matrix, Ba: Matrix, ctrl: ControllerConfig, period: float, with_delay: bool
) -> Matrix:
    """K with A_a + B_a K stable: pole placement of ``regulator_poles`` or LQR."""
    if not _stabilizable(Aa, Ba):
        raise DesignError("(A, B) is not stabilizable: the regulator cannot be designed")
    if ctrl.gain_design == "lqr":
        weights = list(ctrl.lqr_state_weights) + ([0.0] if with_delay else [])
        K, _, _ = control.dlqr(Aa, Ba, np.diag(weights), np.array([[ctrl.lqr_input_weight]]))
        return -np.asarray(K, dtype=float)
    poles = list(ctrl.regulator_poles) + ([ctrl.delay_pole] if with_delay else [])
    poles_z = np.exp(np.array(poles, dtype=complex) * period)
    return -_place(Aa, Ba, poles_z, "regulator")


def _van_loan(Ac: Matrix, Qc: Matrix, period: float) -> Matrix:
    """Discrete covariance of white noise of spectral density Qc over one period."""
    n = Ac.shape[0]
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = -Ac
    big[:n, n:] = Qc
    big[n:, n:] = Ac.T
    e = scipy.linalg.expm(big * period)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    return np.asarray(0.5 * (qd + qd.T))


def observer_design(
    model: DesignModel, scenario: Scenario, kind: str | None = None
) -> ObserverDesign:
    """The augmented disturbance observer (or a plain state estimator for ``none``)."""
    ctrl = scenario.controller
    kind = kind or ctrl.observer
    period = scenario.period_s
    if kind == "none":
        Ac, Bc = model.A, model.B
        Cc = model.C
        poles = ctrl.observer_poles[:2]
    else:
        # z = [x; d; d']: d enters x2' through P's d column, and evolves by S_d.
        Ac = np.zeros((4, 4))
        Ac[:2, :2] = model.A
        Ac[:2, 2:] = model.P[:, 2:]
        Ac[2:, 2:] = model.S[2:, 2:]
        Bc = np.vstack([model.B, np.zeros((2, 1))])
        Cc = np.hstack([model.C, np.zeros((1, 2))])
        poles = ctrl.observer_poles
    dm = discretize(
        Ac, Bc, np.zeros((Ac.shape[0], 1)), np.zeros((1, 1)), period, scenario.loop.command_delay_s
    )
    Az, B0, B1 = dm.Ad, dm.B0, dm.B1
    CA = Cc @ Az
    if not _observable(Az, CA):
        raise DesignError(f"the {kind} observer model is not observable from the encoder")
    if kind == "kalman":
        R = quantization_variance(scenario.encoder.counts_per_rev) + scenario.encoder.noise_rad**2
        Qc = np.zeros((4, 4))
        Qc[1, 1] = ctrl.kalman_accel_psd
        Qc[3, 3] = ctrl.kalman_disturbance_psd
        Qd = _van_loan(Ac, Qc, period)
        try:
            _, P_prior, _ = control.dlqe(Az, np.eye(4), Cc, Qd, np.array([[R]]))
        except Exception as exc:
            raise DesignError(f"steady-state Kalman design failed: {exc}") from None
        P_prior = np.asarray(P_prior, dtype=float)
        L = P_prior @ Cc.T / float((Cc @ P_prior @ Cc.T)[0, 0] + R)
        poles_z = np.linalg.eigvals(Az - L @ CA)
        return ObserverDesign(kind, Az, B0, B1, Cc, L, poles_z, Qd=Qd, R=R, P_prior=P_prior)
    poles_z = np.exp(np.array(poles, dtype=complex) * period)
    L = _place(Az.T, CA.T, poles_z, "observer").T
    return ObserverDesign(kind, Az, B0, B1, Cc, L, np.linalg.eigvals(Az - L @ CA))


def net_torque_limit(scenario: Scenario) -> float:
    """Largest net torque |u| the allocation can produce within the drive clamp."""
    ctrl = scenario.controller
    limit = scenario.drive.torque_limit_nm
    return limit - ctrl.bias_nm if ctrl.drive == "dual" else limit


def design_regulator(scenario: Scenario) -> RegulatorDesign:
    """Full design for ``law = "regulator"``: Francis, K, observer, torque limit."""
    model = design_model(scenario)
    period = scenario.period_s
    dm = discretize(model.A, model.B, model.P, model.S, period, scenario.loop.command_delay_s)
    Aa, Ba, Pa, Ca = delay_augmented(dm, model.C)
    if not _stabilizable(Aa, Ba):
        raise DesignError("(A, B) is not stabilizable: the regulator cannot be designed")
    francis_c = solve_francis(model.A, model.B, model.P, model.C, model.Q, model.S)
    francis_d = solve_francis(Aa, Ba, Pa, Ca, model.Q, dm.Sd)
    K = regulator_gain(Aa, Ba, scenario.controller, period, with_delay=Aa.shape[0] == 3)
    poles_z = np.linalg.eigvals(Aa + Ba @ K)
    if np.max(np.abs(poles_z)) >= 1.0:
        raise DesignError("the regulator design is unstable in discrete time")
    obs = observer_design(model, scenario)
    return RegulatorDesign(
        model=model,
        discrete=dm,
        francis=francis_d,
        francis_continuous=francis_c,
        K=K,
        poles_z=poles_z,
        observer=obs,
        u_max=net_torque_limit(scenario),
        period=period,
    )


@dataclass(frozen=True)
class PidGains:
    """u = Kp e + Ki int e + Kd de/dt (derivative through a first-order filter)."""

    kp: float
    ki: float
    kd: float
    bandwidth: float  # rad/s: all three closed-loop poles of the rigid model at -bandwidth
    derivative_filter: float  # rad/s
    u_max: float
    period: float


def design_pid(scenario: Scenario) -> PidGains:
    """Conventional PID tuned by pole placement on the rigid-body model.

    Rule: with J theta'' + b theta' - g theta = N u (g the signed gravity
    stiffness m g l, inverted positive) and PID on e = r - theta, put all three
    closed-loop poles at -w, w the regulator's slowest pole magnitude unless
    ``pid_bandwidth_rad_s`` is set: J s^3 + (b + N Kd) s^2 + (N Kp - g) s + N Ki
    = J (s + w)^3.
    """
    ctrl = scenario.controller
    dual = ctrl.drive == "dual"
    rigid = rigid_model(scenario.plant, 2 if dual else 1)
    b = rigid.viscous + rigid.preload_friction * (rigid.gear_ratio * ctrl.bias_nm if dual else 0.0)
    w = ctrl.pid_bandwidth_rad_s or min(abs(p) for p in ctrl.regulator_poles)
    J, N, g = rigid.inertia, rigid.gear_ratio, rigid.gravity
    return PidGains(
        kp=(3.0 * J * w * w + g) / N,
        ki=J * w**3 / N,
        kd=(3.0 * J * w - b) / N,
        bandwidth=w,
        derivative_filter=ctrl.pid_derivative_filter_rad_s,
        u_max=net_torque_limit(scenario),
        period=scenario.period_s,
    )

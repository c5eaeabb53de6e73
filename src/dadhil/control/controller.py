"""The controller: one pure object stepped once per control period.

``step(t, counts)`` takes the sample time and the encoder reading of that cycle
(``None`` when the frame was missing or rejected: the observer then predicts
only) and returns the two drive torque commands (motor side, N m). There is no
clock, no bus and no I/O here: the offline simulation and the real-time loop
call the same object, which is what makes lockstep comparisons exact.

The hot path works on plain Python floats with gains precomputed from the
design (a matrix-vector product of this size is several times cheaper in floats
than through numpy). The time-varying Kalman filter runs through filterpy until
its covariance has converged, then hands over to the same float fast path with
the steady-state gain; a missing reading takes it back to the covariance form.

Allocation (docs/design.md §3.8): dual drive ``tau1 = tau_b + max(u, 0)``,
``tau2 = tau_b + max(-u, 0)``; single motor ``tau1 = u``, ``tau2 = 0``. The net
command is saturated to what the allocation can deliver inside the drive clamp,
and the observer is fed the saturated value, so it never winds up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from filterpy.kalman import KalmanFilter

from dadhil.config import ReferenceConfig, Scenario
from dadhil.control.design import PidGains, RegulatorDesign, design_pid, design_regulator
from dadhil.protocol.encoder import counts_to_rad


class Reference:
    """r(t) and r'(t) of a :class:`~dadhil.config.ReferenceConfig` (pure)."""

    def __init__(self, cfg: ReferenceConfig) -> None:
        self.cfg = cfg
        self._omega = 2.0 * math.pi * cfg.frequency_hz
        self.amplitude = abs(cfg.amplitude_rad)

    def __call__(self, t: float) -> tuple[float, float]:
        cfg = self.cfg
        tau = t - cfg.start_s
        if cfg.kind == "constant" or tau < 0.0:
            return cfg.offset_rad, 0.0
        if cfg.kind == "step":
            return cfg.offset_rad + cfg.amplitude_rad, 0.0
        w = self._omega
        return (
            cfg.offset_rad + cfg.amplitude_rad * math.sin(w * tau),
            cfg.amplitude_rad * w * math.cos(w * tau),
        )


@dataclass(frozen=True)
class Allocation:
    """Net torque u -> (tau1, tau2) for the dual drive with bias, or the single motor."""

    dual: bool
    bias: float
    u_max: float

    @classmethod
    def for_scenario(cls, scenario: Scenario, u_max: float) -> Allocation:
        ctrl = scenario.controller
        return cls(ctrl.drive == "dual", ctrl.bias_nm, u_max)

    def split(self, u: float) -> tuple[float, float]:
        if self.dual:
            if u >= 0.0:
                return self.bias + u, self.bias
            return self.bias, self.bias - u
        return u, 0.0


class Controller(Protocol):
    """What the simulation and the real-time loop need from a controller."""

    reference: Reference  # r(t), r'(t): what the controller tracks
    allocation: Allocation
    u: float
    disturbance: float
    error: float  # the estimated angle minus r [rad]
    speed: float  # the estimated speed theta' [rad/s]
    r: float  # the reference of the last step [rad]
    innovation: float  # reading minus its prediction [rad] (0 without a reading or a model)

    def reset(self) -> None: ...

    def step(self, t: float, counts: int | None) -> tuple[float, float]: ...

    def coast(self, t: float) -> None: ...


def _floats(m: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(m, dtype=float).ravel()]


class RegulatorController:
    """Output regulator u = K (xi - Pi w) + Gamma w with the augmented observer.

    xi = [theta, theta', u[k-1]] (the delay state, when the design has one) and
    w = [r, r', d, d'], with d and d' from the observer (zero for the plain
    estimator, ``observer = "none"``).
    """

    def __init__(self, design: RegulatorDesign, scenario: Scenario) -> None:
        self.design = design
        self.counts_per_rev = scenario.encoder.counts_per_rev
        self.reference = Reference(scenario.reference)
        self.allocation = Allocation.for_scenario(scenario, design.u_max)
        obs = design.observer
        self._n = obs.Az.shape[0]
        self._Az = [_floats(row) for row in obs.Az]
        self._B0 = _floats(obs.B0)
        self._B1 = _floats(obs.B1)
        self._L = _floats(obs.L)
        K = design.K
        Pi, Gamma = design.francis.Pi, design.francis.Gamma
        self._Kx = _floats(K[0, :2])
        self._Ku = float(K[0, 2]) if K.shape[1] == 3 else 0.0
        self._Gw = _floats(Gamma - K @ Pi)  # u = Kx x + Ku u[k-1] + (Gamma - K Pi) w
        self._disturbance_states = obs.has_disturbance
        self._kf: KalmanFilter | None = None
        self._kalman_tol = scenario.controller.kalman_settle_tol
        self._P_prior = obs.P_prior if obs.P_prior is not None else np.zeros((0, 0))
        self._initial_theta = scenario.plant.initial_angle_rad
        self.reset()

    def reset(self) -> None:
        self.z = [0.0] * self._n
        self._started = False
        self.u = 0.0
        self._u_prev = 0.0
        self.disturbance = 0.0
        self.error = 0.0
        self.speed = 0.0
        self.innovation = 0.0
        self.r = 0.0
        self.kalman_converged_at: float | None = None
        if self.design.observer.kind == "kalman":
            self._kf = self._make_kalman()
            self._fast = False
        else:
            self._fast = True

    def _make_kalman(self) -> KalmanFilter:
        obs = self.design.observer
        assert obs.Qd is not None and obs.R is not None
        kf = KalmanFilter(dim_x=self._n, dim_z=1, dim_u=2)
        kf.F = obs.Az.copy()
        kf.B = np.hstack([obs.B0, obs.B1])
        kf.H = obs.Cz.copy()
        kf.Q = obs.Qd.copy()
        kf.R = np.array([[obs.R]])
        # Start unsure: the angle to a few counts, speed and disturbance loosely.
        kf.P = np.diag([obs.R * 100.0, 1.0, 100.0, 1e4])
        return kf

    def _start(self, y: float) -> None:
        """Initialise the estimate from the first reading (no bump at start)."""
        self.z = [y] + [0.0] * (self._n - 1)
        if self._kf is not None:
            self._kf.x = np.array(self.z).reshape(-1, 1)
        self._started = True

    def step(self, t: float, counts: int | None) -> tuple[float, float]:
        y = None if counts is None else counts_to_rad(counts, self.counts_per_rev)
        if not self._started:
            if y is None:
                return self.allocation.split(0.0)
            self._start(y)
        if self._fast and (y is not None or self._kf is None):
            z = self._correct(y)
        else:
            z = self._kalman_correct(y)
        r, rd = self.reference(t)
        if self._disturbance_states:
            d, dd = z[2], z[3]
        else:
            d = dd = 0.0
        gw = self._Gw
        kx = self._Kx
        u = kx[0] * z[0] + kx[1] * z[1] + self._Ku * self._u_prev
        u += gw[0] * r + gw[1] * rd + gw[2] * d + gw[3] * dd
        u_max = self.allocation.u_max
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        if self._fast:
            self._predict(z, u, self._u_prev)
        else:
            self._kalman_predict(t, u, y is not None)
        self._u_prev = u
        self.u = u
        self.disturbance = d
        self.error = z[0] - r
        self.speed = z[1]
        self.r = r
        return self.allocation.split(u)

    def coast(self, t: float) -> None:
        """A cycle that passed without us: no reading, and the drives held the last command.

        The real-time loop calls it for encoder frames it learns were lost (from
        the alive counter), so the observer's clock stays in step with the plant.
        """
        if not self._started:
            return
        z = self.z if self._kf is None else self._kalman_correct(None)
        u = self._u_prev
        if self._fast:
            self._predict(z, u, u)
        else:
            self._kalman_predict(t, u, False)

    def _correct(self, y: float | None) -> list[float]:
        """Fast path: z = z_pred + L (y - theta_pred), unrolled for 2 or 4 states."""
        z = self.z
        if y is None:
            self.innovation = 0.0
            return z
        innov = y - z[0]
        self.innovation = innov
        L = self._L
        if self._n == 4:
            return [
                z[0] + L[0] * innov,
                z[1] + L[1] * innov,
                z[2] + L[2] * innov,
                z[3] + L[3] * innov,
            ]
        return [z[0] + L[0] * innov, z[1] + L[1] * innov]

    def _predict(self, z: list[float], u: float, u_prev: float) -> None:
        """Fast path: z_pred = Az z + B0 u[k] + B1 u[k-1], unrolled."""
        A, B0, B1 = self._Az, self._B0, self._B1
        if self._n == 4:
            z0, z1, z2, z3 = z
            a0, a1, a2, a3 = A
            self.z = [
                a0[0] * z0 + a0[1] * z1 + a0[2] * z2 + a0[3] * z3 + B0[0] * u + B1[0] * u_prev,
                a1[0] * z0 + a1[1] * z1 + a1[2] * z2 + a1[3] * z3 + B0[1] * u + B1[1] * u_prev,
                a2[0] * z0 + a2[1] * z1 + a2[2] * z2 + a2[3] * z3 + B0[2] * u + B1[2] * u_prev,
                a3[0] * z0 + a3[1] * z1 + a3[2] * z2 + a3[3] * z3 + B0[3] * u + B1[3] * u_prev,
            ]
        else:
            z0, z1 = z
            a0, a1 = A
            self.z = [
                a0[0] * z0 + a0[1] * z1 + B0[0] * u + B1[0] * u_prev,
                a1[0] * z0 + a1[1] * z1 + B0[1] * u + B1[1] * u_prev,
            ]

    def _kalman_correct(self, y: float | None) -> list[float]:
        """Covariance form (filterpy); entered at start and after a missing reading."""
        kf = self._kf
        assert kf is not None
        if self._fast:  # a reading is missing: the covariance grows again from steady state
            self._fast = False
            kf.x = np.array(self.z).reshape(-1, 1)
            kf.P = self._P_prior.copy()
        if y is not None:
            self.innovation = y - float(kf.x[0, 0])
            kf.update(np.array([[y]]))
        else:
            self.innovation = 0.0
        return [float(v) for v in kf.x.ravel()]

    def _kalman_predict(self, t: float, u: float, measured: bool) -> None:
        kf = self._kf
        assert kf is not None
        kf.predict(u=np.array([[u], [self._u_prev]]))
        self.z = [float(v) for v in kf.x.ravel()]
        if measured and self._settled(kf):
            self._fast = True
            if self.kalman_converged_at is None:
                self.kalman_converged_at = t

    def _settled(self, kf: KalmanFilter) -> bool:
        L_ss = self.design.observer.L
        gap = float(np.max(np.abs(kf.K - L_ss)))
        return gap <= self._kalman_tol * float(np.max(np.abs(L_ss)))


class PidController:
    """Conventional PID on e = r - theta with a filtered derivative and anti-windup.

    The derivative is taken on the error through a first-order filter at
    ``derivative_filter`` rad/s (backward Euler); the integrator stops while
    the output is saturated in the direction of the error (conditional
    integration), the usual anti-windup of a conventional drive controller.
    """

    def __init__(self, gains: PidGains, scenario: Scenario) -> None:
        self.gains = gains
        self.counts_per_rev = scenario.encoder.counts_per_rev
        self.reference = Reference(scenario.reference)
        self.allocation = Allocation.for_scenario(scenario, gains.u_max)
        wf, T = gains.derivative_filter, gains.period
        self._alpha = 1.0 / (1.0 + wf * T)
        self._beta = wf / (1.0 + wf * T)
        self.reset()

    def reset(self) -> None:
        self._integral = 0.0
        self._e_prev: float | None = None
        self._deriv = 0.0
        self._y = 0.0
        self.u = 0.0
        self.disturbance = 0.0
        self.error = 0.0
        self.speed = 0.0
        self.innovation = 0.0  # no model, nothing predicted
        self.r = 0.0

    def coast(self, t: float) -> None:
        """A lost cycle: the PID has no model to predict with, so it keeps its state."""

    def step(self, t: float, counts: int | None) -> tuple[float, float]:
        g = self.gains
        if counts is not None:
            self._y = counts_to_rad(counts, self.counts_per_rev)
        r, rd = self.reference(t)
        e = r - self._y
        if self._e_prev is None:
            self._e_prev = e
        # Filtered derivative: D[k] = a D[k-1] + b (e[k] - e[k-1]).
        self._deriv = self._alpha * self._deriv + self._beta * (e - self._e_prev)
        self._e_prev = e
        u_free = g.kp * e + g.ki * (self._integral + e * g.period) + g.kd * self._deriv
        saturated = abs(u_free) > g.u_max
        if not (saturated and u_free * e > 0.0):
            self._integral += e * g.period
        u = g.kp * e + g.ki * self._integral + g.kd * self._deriv
        u = max(-g.u_max, min(g.u_max, u))
        self.u = u
        self.error = -e
        self.speed = rd - self._deriv  # the filtered e' = r' - theta'
        self.r = r
        return self.allocation.split(u)


def build_controller(scenario: Scenario) -> RegulatorController | PidController:
    """The controller the scenario's ``[controller]`` section describes, designed for
    the scenario's model (:meth:`~dadhil.config.Scenario.for_design`: its ``[design]``
    values where it gives them, else the truth's)."""
    scenario = scenario.for_design()
    if scenario.controller.law == "pid":
        return PidController(design_pid(scenario), scenario)
    return RegulatorController(design_regulator(scenario), scenario)

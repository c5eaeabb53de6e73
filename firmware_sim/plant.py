"""Truth plant: a pendulum driven by two geared motors through backlash.

This is the rig the controller does not know exactly. It is richer than the
controller's design model: two motor rotors, each meshing with the load gear
through its own dead-zone (backlash) with stiffness and contact-only damping
(Nordin & Gutman, Automatica 2002), the mirrored second motor, preload-dependent
friction, drive current-loop lag, torque clamp and slew limit, and gravity.

Coordinates are load side: a motor angle is its rotor angle divided by the gear
ratio N; a motor torque tau (motor side, N m) acts on its rotor as N * tau.
Motor 2 is mounted mirrored, so its positive command pushes the load negative.

State vector ``x`` (float64, length :data:`STATE_SIZE`), indices in :class:`S`:
load angle/velocity, motor angles/velocities, drive output torques (after the
current-loop lag), drive set-points (after clamp and slew), gap-crossing counts,
in-gap flags, time, and the drive's limit flags for the last call.

The rig has a holding brake (``p[P.HOLD] = 1``): while it is applied the load
stands still (set its velocity to zero when applying it) and the rotors still
move and load the meshes, so the drives can preload the gear before release.

One step function serves every caller: :func:`advance` integrates ``n`` fixed
RK4 steps in place. It is compiled with numba (a measured choice, see README):
the pure-Python version of the same function runs when numba is disabled
(``NUMBA_DISABLE_JIT=1``), about 100 times slower. No clock, no I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from dadhil.config import DriveConfig, PlantConfig

FloatArray = NDArray[Any]


class S:
    """Indices into the plant state vector."""

    THETA = 0  # load angle, rad
    OMEGA = 1  # load velocity, rad/s
    THETA_M1 = 2  # motor 1 angle, load side, rad
    OMEGA_M1 = 3
    THETA_M2 = 4  # motor 2 angle, load side (same sign convention as the load)
    OMEGA_M2 = 5
    TAU1 = 6  # drive 1 output torque after current-loop lag, motor side, N m
    TAU2 = 7
    SP1 = 8  # drive 1 set-point after clamp and slew limit
    SP2 = 9
    CROSS1 = 10  # times mesh 1 entered its gap
    CROSS2 = 11
    GAP1 = 12  # 1.0 while mesh 1 is inside its gap
    GAP2 = 13
    TIME = 14  # s
    LIMIT1 = 15  # drive 1 limits hit during the last call: bit 0 clamp, bit 1 slew
    LIMIT2 = 16


STATE_SIZE = 17
LIMIT_CLAMP = 1
LIMIT_SLEW = 2


class P:
    """Indices into the parameter vector built by :func:`plant_params`."""

    J = 0  # pendulum inertia about the pivot, kg m^2
    B = 1  # load viscous friction, N m s/rad
    GRAV = 2  # signed gravity torque coefficient: + m g l inverted, - m g l hanging
    N = 3  # gear ratio
    ALPHA = 4  # backlash half gap, load side, rad
    KS = 5  # mesh stiffness, N m/rad
    CS = 6  # mesh damping (contact only), N m s/rad
    JM = 7  # motor rotor inertia referred to the load (J_m N^2)
    BM = 8  # motor viscous friction referred to the load (b_m N^2)
    KG = 9  # preload friction coefficient k_g, s/rad
    DT = 10  # integration step, s
    LAG = 11  # drive current-loop time constant, s
    LIMIT = 12  # drive torque clamp, N m (motor side)
    SLEW = 13  # drive slew limit, N m/s
    HOLD = 14  # 1.0 while the rig's holding brake clamps the load (it does not move)


PARAM_SIZE = 15


def plant_params(plant: PlantConfig, drive: DriveConfig) -> FloatArray:
    """Pack the validated configuration into the parameter vector of :func:`advance`."""
    p = np.zeros(PARAM_SIZE)
    n = plant.gear_ratio
    mgl = plant.mass_kg * plant.gravity_m_s2 * plant.com_distance_m
    p[P.J] = plant.load_inertia_kg_m2 + plant.mass_kg * plant.com_distance_m**2
    p[P.B] = plant.load_viscous_nms
    p[P.GRAV] = mgl if plant.orientation == "inverted" else -mgl
    p[P.N] = n
    p[P.ALPHA] = plant.backlash_half_gap_rad
    p[P.KS] = plant.mesh_stiffness_nm_rad
    p[P.CS] = plant.mesh_damping_nms_rad
    p[P.JM] = plant.motor_inertia_kg_m2 * n * n
    p[P.BM] = plant.motor_viscous_nms * n * n
    p[P.KG] = plant.preload_friction_s_rad
    p[P.DT] = plant.step_s
    p[P.LAG] = drive.current_lag_s
    p[P.LIMIT] = drive.torque_limit_nm
    p[P.SLEW] = drive.slew_limit_nm_s
    return p


def initial_state(plant: PlantConfig, drive: DriveConfig, preload_nm: float) -> FloatArray:
    """State at t = 0: pendulum at its initial angle, at rest.

    With a preload (dual drive, ``preload_nm > 0``) both drives already push
    ``preload_nm`` and both meshes sit at the static deflection that torque
    causes, so the gear starts closed. Without one, every rotor sits in the
    middle of its gap.
    """
    x = np.zeros(STATE_SIZE)
    theta0 = plant.initial_angle_rad
    x[S.THETA] = theta0
    x[S.OMEGA] = plant.initial_velocity_rad_s
    if preload_nm > 0.0:
        tau = min(preload_nm, drive.torque_limit_nm)
        deflect = plant.backlash_half_gap_rad + plant.gear_ratio * tau / plant.mesh_stiffness_nm_rad
        x[S.THETA_M1] = theta0 + deflect
        x[S.THETA_M2] = theta0 - deflect
        x[S.TAU1] = x[S.TAU2] = x[S.SP1] = x[S.SP2] = tau
    else:
        x[S.THETA_M1] = x[S.THETA_M2] = theta0
        x[S.GAP1] = x[S.GAP2] = 1.0 if plant.backlash_half_gap_rad > 0.0 else 0.0
    x[S.OMEGA_M1] = x[S.OMEGA_M2] = x[S.OMEGA]
    return x


@numba.njit(cache=True, inline="always")
def _mesh(delta: float, ddelta: float, alpha: float, ks: float, cs: float) -> float:
    """Dead-zone mesh torque on the load (positive pushes the load positive)."""
    if delta > alpha:
        t = ks * (delta - alpha) + cs * ddelta
        return t if t > 0.0 else 0.0
    if delta < -alpha:
        t = ks * (delta + alpha) + cs * ddelta
        return t if t < 0.0 else 0.0
    return 0.0


@numba.njit(cache=True)
def _deriv(
    th: float,
    om: float,
    th1: float,
    om1: float,
    th2: float,
    om2: float,
    t1: float,
    t2: float,
    sp1: float,
    sp2: float,
    load: float,
    p: FloatArray,
) -> tuple[float, float, float, float, float, float, float, float]:
    alpha = p[4]
    ks = p[5]
    cs = p[6]
    n = p[3]
    m1 = _mesh(th1 - th, om1 - om, alpha, ks, cs)
    m2 = _mesh(th2 - th, om2 - om, alpha, ks, cs)
    # Grasping torque: what both drives push against each other, load side.
    g1 = t1 if t1 > 0.0 else 0.0
    g2 = t2 if t2 > 0.0 else 0.0
    grasp = n * (g1 if g1 < g2 else g2)
    friction = (p[1] + p[9] * grasp) * om
    if p[14] > 0.0:  # holding brake: the load stands still, the rotors still move
        dom = 0.0
        om = 0.0
    else:
        dom = (m1 + m2 - friction + p[2] * math.sin(th) + load) / p[0]
    dom1 = (n * t1 - p[8] * om1 - m1) / p[7]
    dom2 = (-n * t2 - p[8] * om2 - m2) / p[7]  # mirrored mount
    lag = p[11]
    if lag > 0.0:
        dt1 = (sp1 - t1) / lag
        dt2 = (sp2 - t2) / lag
    else:
        dt1 = 0.0
        dt2 = 0.0
    return om, dom, om1, dom1, om2, dom2, dt1, dt2


@numba.njit(cache=True)
def _drive_setpoint(sp: float, cmd: float, limit: float, slew_step: float) -> tuple[float, int]:
    flags = 0
    target = cmd
    if target > limit:
        target = limit
        flags |= 1
    elif target < -limit:
        target = -limit
        flags |= 1
    step = target - sp
    if step > slew_step:
        step = slew_step
        flags |= 2
    elif step < -slew_step:
        step = -slew_step
        flags |= 2
    return sp + step, flags


@numba.njit(cache=True)
def advance(x: FloatArray, p: FloatArray, cmd1: float, cmd2: float, load: float, n: int) -> None:
    """Integrate ``n`` plant steps of ``p[P.DT]`` in place (classic RK4).

    ``cmd1``, ``cmd2``: torque commands reaching drive 1 and 2 (motor side, N m),
    held over the ``n`` steps; each drive clamps and slew-limits them once per
    step, then its current loop lags them. ``load``: external load torque on the
    pendulum (load side, N m). Gap crossings and limit flags update in ``x``.
    """
    dt = p[10]
    h2 = 0.5 * dt
    alpha = p[4]
    slew_step = p[13] * dt
    limit = p[12]
    lag = p[11]
    flags1 = 0
    flags2 = 0
    th, om, th1, om1, th2, om2, t1, t2 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    sp1, sp2 = x[8], x[9]
    for _ in range(n):
        sp1, f1 = _drive_setpoint(sp1, cmd1, limit, slew_step)
        sp2, f2 = _drive_setpoint(sp2, cmd2, limit, slew_step)
        flags1 |= f1
        flags2 |= f2
        if lag <= 0.0:
            t1 = sp1
            t2 = sp2
        a0, a1, a2, a3, a4, a5, a6, a7 = _deriv(
            th, om, th1, om1, th2, om2, t1, t2, sp1, sp2, load, p
        )
        b0, b1, b2, b3, b4, b5, b6, b7 = _deriv(
            th + h2 * a0, om + h2 * a1, th1 + h2 * a2, om1 + h2 * a3,
            th2 + h2 * a4, om2 + h2 * a5, t1 + h2 * a6, t2 + h2 * a7, sp1, sp2, load, p,
        )  # fmt: skip
        c0, c1, c2, c3, c4, c5, c6, c7 = _deriv(
            th + h2 * b0, om + h2 * b1, th1 + h2 * b2, om1 + h2 * b3,
            th2 + h2 * b4, om2 + h2 * b5, t1 + h2 * b6, t2 + h2 * b7, sp1, sp2, load, p,
        )  # fmt: skip
        d0, d1, d2, d3, d4, d5, d6, d7 = _deriv(
            th + dt * c0, om + dt * c1, th1 + dt * c2, om1 + dt * c3,
            th2 + dt * c4, om2 + dt * c5, t1 + dt * c6, t2 + dt * c7, sp1, sp2, load, p,
        )  # fmt: skip
        k = dt / 6.0
        th += k * (a0 + 2.0 * (b0 + c0) + d0)
        om += k * (a1 + 2.0 * (b1 + c1) + d1)
        th1 += k * (a2 + 2.0 * (b2 + c2) + d2)
        om1 += k * (a3 + 2.0 * (b3 + c3) + d3)
        th2 += k * (a4 + 2.0 * (b4 + c4) + d4)
        om2 += k * (a5 + 2.0 * (b5 + c5) + d5)
        t1 += k * (a6 + 2.0 * (b6 + c6) + d6)
        t2 += k * (a7 + 2.0 * (b7 + c7) + d7)
        in1 = 1.0 if abs(th1 - th) < alpha else 0.0
        in2 = 1.0 if abs(th2 - th) < alpha else 0.0
        if in1 > x[12]:
            x[10] += 1.0
        if in2 > x[13]:
            x[11] += 1.0
        x[12] = in1
        x[13] = in2
    x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7] = th, om, th1, om1, th2, om2, t1, t2
    x[8], x[9] = sp1, sp2
    x[14] += n * dt
    x[15] = flags1
    x[16] = flags2


def energy(x: FloatArray, p: FloatArray) -> float:
    """Mechanical energy: kinetic + gravity potential + mesh spring potential, J.

    Conserved by :func:`advance` when friction, damping and inputs are zero
    (up to the integration error); the tests use it for that.
    """
    kinetic = 0.5 * p[P.J] * x[S.OMEGA] ** 2 + 0.5 * p[P.JM] * (
        x[S.OMEGA_M1] ** 2 + x[S.OMEGA_M2] ** 2
    )
    potential = p[P.GRAV] * math.cos(x[S.THETA])
    for idx in (S.THETA_M1, S.THETA_M2):
        excess = abs(x[idx] - x[S.THETA]) - p[P.ALPHA]
        if excess > 0.0:
            potential += 0.5 * p[P.KS] * excess**2
    return float(kinetic + potential)


class PeriodStepper:
    """Advance the plant one control period at a time, with the command delay.

    A command handed over at the start of a period reaches the drives
    ``delay_steps`` plant steps later; until then the previous one acts. This
    is the timing of the offline simulation and of the emulator's lockstep
    mode, written once so the two agree to the bit.
    """

    def __init__(self, x: FloatArray, p: FloatArray, period_s: float, delay_s: float) -> None:
        dt = float(p[P.DT])
        self.x = x
        self.p = p
        self.n_sub = round(period_s / dt)
        self.delay_steps = min(self.n_sub, round(delay_s / dt))
        self.rest = self.n_sub - self.delay_steps
        self.applied = (float(x[S.SP1]), float(x[S.SP2]))

    def period(self, cmd1: float, cmd2: float, load: float) -> None:
        x, p = self.x, self.p
        if self.delay_steps:
            prev1, prev2 = self.applied
            advance(x, p, prev1, prev2, load, self.delay_steps)
        if self.rest:
            if self.delay_steps:  # the limit flags cover the whole period, both parts
                flags1, flags2 = int(x[S.LIMIT1]), int(x[S.LIMIT2])
                advance(x, p, cmd1, cmd2, load, self.rest)
                x[S.LIMIT1] = flags1 | int(x[S.LIMIT1])
                x[S.LIMIT2] = flags2 | int(x[S.LIMIT2])
            else:
                advance(x, p, cmd1, cmd2, load, self.rest)
        self.applied = (cmd1, cmd2)

"""``dadhil check --jog``: act as the controller for a few seconds and measure the rig.

The jog core is pure (:class:`JogLimits`, :func:`check_jog_limits`, the gap's
flight model :class:`GapModel` / :func:`excess_model` / :func:`estimate_gap`,
the judging of signs, gap and preload); the shell (:class:`BusSession`) owns the
bus and the clock and speaks to the drives through the controller node's
:class:`~dadhil.node.drives.DriveLink`; :func:`run_jog` runs the procedure of
:mod:`dadhil.app.check`'s docstring step by step and :func:`judge_jog` judges
it. Limits: one rig, both drive profiles, the load encoder's ENC_POS as the
reading.
"""

from __future__ import annotations

import gc
import logging
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from dadhil.app.check_passive import CheckError
from dadhil.app.verdict import Item, Verdict
from dadhil.config import DriveConfig, PlantConfig, Scenario
from dadhil.node.drives import DriveLink, drive_profile
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import TWO_PI, counts_to_rad
from dadhil.protocol.errors import FrameError
from dadhil.protocol.frame import Frame
from dadhil.protocol.values import ControllerState, DriveMode, DriveState, EstopReason, Node

log = logging.getLogger("dadhil.check")

GAP_TOLERANCE = 0.50
"""Relative error of the measured backlash gap that still passes.

Measured on the emulator (``paper``, 0.05 N m jog, the median of 3 steps per run,
5 native and 6 ODrive runs on a loaded 2-core VM): -12 % to +28 % on a correct
rig, +80 % to +98 % on one with twice the configured gap (3 runs). Timing the flight from the
command without the rig's command delay and half a period read +25 % to +58 %
(the flight's square is the gap); :class:`GapModel` now counts them. 50 % passes
the first and fails the second."""
GRAVITY_MARGIN = 2.0  # the jog torque must beat gravity at the envelope's edge by this
HOLD_OMEGA = 15.0  # rad/s, natural frequency of the PD hold
HOLD_ZETA = 0.8
GAP_STEP_TRAVEL_RAD = 0.01  # the gap step ends when the load has moved this beyond free fall


@dataclass(frozen=True)
class JogLimits:
    torque_nm: float
    envelope_rad: float


def gravity_torque_nm(p: PlantConfig, angle_rad: float) -> float:
    """Motor-side torque gravity exerts at a load angle: m g l |sin| / N."""
    return p.mass_kg * p.gravity_m_s2 * p.com_distance_m * abs(math.sin(angle_rad)) / p.gear_ratio


def check_jog_limits(
    scenario: Scenario, torque_nm: float | None, envelope_rad: float | None
) -> JogLimits:
    """The jog's limits, refused (:class:`CheckError`) before anything is sent."""
    if torque_nm is None or envelope_rad is None:
        raise CheckError("--jog needs --torque-limit NM and --envelope-rad RAD")
    limit = scenario.drive.torque_limit_nm
    if not 0 < torque_nm <= limit:
        raise CheckError(
            f"--torque-limit {torque_nm:g}: expected 0 < NM <= the drive limit "
            f"drive.torque_limit_nm = {limit:g} of {scenario.source}"
        )
    if not 0 < envelope_rad <= 1.0:
        raise CheckError(f"--envelope-rad {envelope_rad:g}: expected 0 < RAD <= 1")
    edge = abs(scenario.plant.initial_angle_rad) + envelope_rad
    need = GRAVITY_MARGIN * gravity_torque_nm(scenario.plant, min(edge, math.pi / 2))
    if torque_nm < need:
        raise CheckError(
            f"--torque-limit {torque_nm:g}: gravity at the envelope's edge needs at least "
            f"{need:.4g} N m for the jog's direction to be the drive's"
        )
    return JogLimits(torque_nm, envelope_rad)


def judge_sign(drive: int, moved_rad: float | None, envelope_rad: float) -> Item:
    """Drive 1 positive must move the load positive, drive 2 positive negative.

    ``moved_rad``: load travel caused by a positive command on the drive (None:
    not measured). Less than 1 % of the envelope is no evidence either way.
    """
    name = f"DRV{drive} sign"
    if moved_rad is None:
        return Item(name, Verdict.SKIP, "not measured", "")
    want = 1.0 if drive == 1 else -1.0
    value = f"{moved_rad:+.4f} rad for a positive command"
    figures = {"moved_rad": moved_rad}
    if abs(moved_rad) < 0.01 * envelope_rad:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} did not move the load: is its motor connected and the brake off?",
            figures,
        )
    if math.copysign(1.0, moved_rad) != want:
        way = "positive" if drive == 1 else "negative (mirrored mount)"
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} sign is wrong: a positive command must move the load {way}; "
            "swap its motor phases or invert its torque sign in the drive",
            figures,
        )
    return Item(name, Verdict.PASS, value, "", figures)


@dataclass(frozen=True)
class GapModel:
    """What :func:`estimate_gap` assumes of the rig (all from the scenario, load side)."""

    rotor_accel: float  # N tau / J_m': the free rotor's acceleration relative to the load
    pair_accel: float  # N tau / (J + J_m'): the load's extra acceleration once in contact
    lag_s: float  # command delay, half a period and the current-loop lag: tau this late
    restitution: float = 0.0  # of the hit: the load gets (1 + e) times the inelastic momentum

    @classmethod
    def of(cls, scenario: Scenario, torque_nm: float) -> GapModel:
        p = scenario.plant
        n = p.gear_ratio
        jm = p.motor_inertia_kg_m2 * n * n
        j = p.load_inertia_kg_m2 + p.mass_kg * p.com_distance_m**2
        # A damped contact spring between the rotor and the (much heavier) load:
        # zeta = c_s / (2 sqrt(k_s J_m')), e = exp(-pi zeta / sqrt(1 - zeta^2)).
        zeta = p.mesh_damping_nms_rad / (2 * math.sqrt(p.mesh_stiffness_nm_rad * jm))
        e = math.exp(-math.pi * zeta / math.sqrt(1 - zeta * zeta)) if zeta < 1 else 0.0
        # The step reaches the rotor after the command delay (the rig's, from the
        # scenario), half a period on average (commands act at period boundaries),
        # and the current loop's lag: a flight timed from the send without them
        # reads long, and the gap (t_f squared) longer still.
        lag = scenario.drive.current_lag_s + scenario.loop.command_delay_s + 0.5 * scenario.period_s
        return cls(n * torque_nm / jm, n * torque_nm / (j + jm), lag, e)


def excess_model(model: GapModel, flight_s: float, t: float) -> float:
    """Load travel beyond free fall at ``t`` after the step, for a flight of ``flight_s``.

    After the hit (at ``lag + flight``) the load takes the rotor's momentum
    and the pair accelerates together: ``dv (t - t_hit) + a (t - t_hit)^2 / 2``
    with ``dv = (1 + e) a_pair * flight`` (the rotor's relative velocity a_r t_f
    times J_m' / (J + J_m'), times 1 + e for a hit with restitution e).
    """
    dt = t - model.lag_s - flight_s
    if dt <= 0:
        return 0.0
    kick = (1.0 + model.restitution) * model.pair_accel * flight_s
    return kick * dt + 0.5 * model.pair_accel * dt * dt


def estimate_gap(
    model: GapModel, times: Sequence[float], excess: Sequence[float]
) -> tuple[float, float]:
    """Backlash half gap alpha from one step: ``(alpha_rad, flight_s)``.

    ``times``: seconds since the step command; ``excess``: load travel beyond
    free fall (rad, signed in the step's direction). The flight time is the
    least-squares fit of :func:`excess_model` (a grid of 0.1 ms, 0..200 ms),
    and alpha = a_r t_f^2 / 4 (the rotor crosses 2 alpha from rest relative
    to the load). Raises ValueError with fewer than 10 samples.
    """
    if len(times) < 10 or len(times) != len(excess):
        raise ValueError("estimate_gap needs at least 10 samples of times and excess")
    tf = np.arange(2001)[:, None] * 1e-4
    dt = np.maximum(np.asarray(times)[None, :] - model.lag_s - tf, 0.0)
    kick = 1.0 + model.restitution
    predicted = model.pair_accel * (kick * tf * dt + 0.5 * dt * dt)  # excess_model, vectorised
    cost = ((np.asarray(excess)[None, :] - predicted) ** 2).sum(axis=1)
    best = float(tf[int(np.argmin(cost)), 0])
    return model.rotor_accel * best * best / 4.0, best


def judge_gap(measured: Sequence[float], configured: float, tolerance: float) -> Item:
    """Median of the measured half gaps against ``plant.backlash_half_gap_rad``."""
    if not measured:
        return Item("backlash gap", Verdict.SKIP, "not measured", "")
    med = statistics.median(measured)
    rel = (med - configured) / configured if configured > 0 else math.inf
    value = f"half gap {med * 1e3:.1f} mrad (scenario {configured * 1e3:.1f} mrad, {rel:+.0%})"
    figures = {"measured_rad": list(measured), "median_rad": med, "configured_rad": configured}
    figures["relative_error"] = rel
    if abs(rel) > tolerance:
        return Item(
            "backlash gap",
            Verdict.FAIL,
            value,
            f"backlash gap off by {rel:+.0%} (tolerance {tolerance:.0%}): set "
            "plant.backlash_half_gap_rad to the rig's, or fix the gear mesh",
            figures,
        )
    return Item("backlash gap", Verdict.PASS, value, "", figures)


def judge_preload(holds: dict[float, bool], bias_nm: float) -> Item:
    """``holds``: preload tried -> the load stayed still. The configured bias must hold."""
    if not holds:
        return Item("preload", Verdict.SKIP, "not measured", "")
    held = sorted(b for b, ok in holds.items() if ok)
    smallest = held[0] if held else None
    figures = {"tried_nm": {f"{b:g}": ok for b, ok in holds.items()}, "smallest_nm": smallest}
    figures["bias_nm"] = bias_nm
    if smallest is None or not holds.get(bias_nm, False):
        return Item(
            "preload",
            Verdict.FAIL,
            f"the bias {bias_nm:g} N m does not hold the load still",
            "raise controller.bias_nm, or look for friction or ripple in the drives",
            figures,
        )
    return Item(
        "preload",
        Verdict.PASS,
        f"holds from {smallest:g} N m (bias {bias_nm:g} N m)",
        "",
        figures,
    )


def still(angles: Sequence[float], count_rad: float) -> bool:
    """The preload test's "the load stays still": the readings' std is below 3 counts.

    A mesh that opens under the hold chatters across its gap (a limit cycle of
    many counts); the hold's steady offset from the start angle (gravity over
    the PD's stiffness) is not the mesh's doing and is not judged.
    """
    if len(angles) < 10:
        return False
    return statistics.pstdev(angles) < 3 * count_rad


class JogStop(Exception):
    """The jog stops now (envelope, a drive FAULT, a signal): the reason is the message."""


@dataclass
class _Reading:
    t: float
    theta: float
    omega: float


def drive_link(drive: DriveConfig, codec: Codec) -> DriveLink:
    """The ``[drive]``'s drives as the jog speaks to them: node/drives' link of its profile."""
    return DriveLink(drive_profile(drive, codec, codec.receiver(None)))


MIN_DISARM_S = 0.05  # a disarm sends its commands at least this long


class BusSession:
    """The bus, the clock and the frames: everything the jog needs, nothing it decides.

    :meth:`cycle` sends the commands given (``None`` torque: disabled) through
    the profile's :class:`~dadhil.node.drives.DriveLink` (as the supervisor
    does, but a mode the profile asks apart goes out before the torque: the jog's
    first torque is not zero), and a heartbeat every 100 ms; :meth:`next_reading`
    waits for the next ENC_POS (the DBC's encoder in both profiles) and hands the
    drives' reports to the link (one that does not parse is counted in
    :attr:`malformed`).
    """

    def __init__(
        self, bus: can.BusABC, codec: Codec, scenario: Scenario, link: DriveLink | None = None
    ) -> None:
        self.bus = bus
        self.codec = codec
        self.scenario = scenario
        self.link = drive_link(scenario.drive, codec) if link is None else link
        self._reports = dict(zip(self.link.profile.report_ids, (0, 1), strict=True))
        self.malformed = 0
        self.rx = codec.receiver(None)
        self.cpr = scenario.encoder.counts_per_rev
        self.enc_id = codec.frame_id("ENC_POS")
        self._hb = codec.encoder("CTRL_HEARTBEAT")
        self._estop = codec.encoder("ESTOP")
        self.hb_state = ControllerState.INIT
        self._last_hb = -math.inf
        self.stop_reason: str | None = None
        self.last: _Reading | None = None

    def send(self, frames: Sequence[Frame]) -> float:
        """Send ``frames`` in order; return the wall time just before the first went out."""
        t = time.time()
        for f in frames:
            msg = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
            self.bus.send(msg, timeout=0.01)
        return t

    def heartbeat(self, state: ControllerState) -> None:
        """CTRL_HEARTBEAT (the emulator's brake lets go on RUNNING) and the link's frames."""
        self.hb_state = state
        beat = Frame(self._hb.frame_id, self._hb.pack(int(state)))
        self.send([beat, *self.link.again()])
        self._last_hb = time.monotonic()

    def _frame(self, msg: can.Message) -> _Reading | None:
        if msg.arbitration_id != self.enc_id:
            index = self._reports.get(msg.arbitration_id)
            if index is not None:
                try:
                    self.link.report(index, msg.data)
                except FrameError:
                    self.malformed += 1
            return None
        try:
            _, values = self.rx.unpack(msg.arbitration_id, msg.data)
        except FrameError:
            return None
        return _Reading(msg.timestamp, counts_to_rad(values[0], self.cpr), values[1])

    def next_reading(self, timeout_s: float = 0.5, *, stoppable: bool = True) -> _Reading:
        deadline = time.monotonic() + timeout_s
        while True:
            if stoppable and self.stop_reason is not None:
                raise JogStop(self.stop_reason)
            left = deadline - time.monotonic()
            if left <= 0:
                raise JogStop(f"no ENC_POS for {timeout_s:g} s")
            msg = self.bus.recv(min(left, 0.05))
            if msg is None or msg.is_error_frame or msg.is_extended_id:
                continue
            reading = self._frame(msg)
            if reading is not None:
                self.last = reading
                return reading

    def cycle(self, tau1: float | None, tau2: float | None) -> float:
        """Commands now (None: disabled), and the heartbeat when 100 ms are up.

        Returns the wall time the commands went out (the bus time of ENC_POS).
        """
        link = self.link
        mode1 = DriveMode.DISABLE if tau1 is None else DriveMode.TORQUE
        mode2 = DriveMode.DISABLE if tau2 is None else DriveMode.TORQUE
        commands = link.commands(tau1 or 0.0, tau2 or 0.0, mode1, mode2)
        t = self.send([*link.requests(mode1, mode2), *commands])
        if time.monotonic() - self._last_hb >= 0.1:
            self.heartbeat(self.hb_state)
        return t

    def disarm(self) -> None:
        """Disable both until no drive reports ARMED (at least 50 ms, at most the
        link's window), then ESTOP (and the profile's own stop) if one still does."""
        start = time.monotonic()
        self.hb_state = ControllerState.STOPPING
        while True:
            elapsed = time.monotonic() - start
            if elapsed >= self.link.profile.confirm_s:
                break
            if elapsed >= MIN_DISARM_S and not self.link.armed:
                break
            self.cycle(None, None)
            with _suppress_stop():
                self.next_reading(0.02, stoppable=False)
        if self.link.armed:
            log.warning("a drive still reports ARMED after the disarm: ESTOP")
            estop = Frame(
                self._estop.frame_id, self._estop.pack(int(Node.CTRL), int(EstopReason.FAULT))
            )
            self.send([estop, *self.link.profile.estop_frames()])


class _suppress_stop:
    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        return exc_type is JogStop


@dataclass
class JogResult:
    moved: dict[int, float | None] = field(default_factory=lambda: {1: None, 2: None})
    gap_traces: list[tuple[list[float], list[float]]] = field(default_factory=list)
    gaps: list[float] = field(default_factory=list)
    flights_s: list[float] = field(default_factory=list)
    preload_holds: dict[float, bool] = field(default_factory=dict)
    preload_stats: dict[str, tuple[float, float]] = field(
        default_factory=dict
    )  # mean off, std counts
    start_rad: float | None = None
    stopped: str | None = None


class _Jog:
    """The jog procedure of the module docstring, step by step, over a :class:`BusSession`."""

    def __init__(self, s: BusSession, scenario: Scenario, limits: JogLimits) -> None:
        self.s = s
        self.sc = scenario
        self.lim = limits
        p = scenario.plant
        self.n = p.gear_ratio
        self.j = p.load_inertia_kg_m2 + p.mass_kg * p.com_distance_m**2
        self.jm = p.motor_inertia_kg_m2 * self.n**2
        self.g = p.mass_kg * p.gravity_m_s2 * p.com_distance_m
        self.g *= 1.0 if p.orientation == "inverted" else -1.0
        jt = self.j + self.jm
        self.kp = (jt * HOLD_OMEGA**2 + max(self.g, 0.0)) / self.n  # motor side, per rad
        self.kd = 2 * HOLD_ZETA * jt * HOLD_OMEGA / self.n
        self.theta0 = 0.0
        self.r = JogResult()

    def reading(self) -> _Reading:
        rd = self.s.next_reading()
        if self.r.start_rad is not None and abs(rd.theta - self.theta0) > self.lim.envelope_rad:
            raise JogStop(
                f"load left the envelope: {rd.theta - self.theta0:+.3f} rad from the start"
            )
        link = self.s.link
        for index in (0, 1):
            if link.state[index] is DriveState.FAULT:
                raise JogStop(link.detail[index])
        return rd

    def pd(self, rd: _Reading, sign: float) -> float:
        u = -self.kp * (rd.theta - self.theta0) - self.kd * rd.omega
        u = max(-self.lim.torque_nm, min(self.lim.torque_nm, u))
        return sign * u

    def arm(self) -> None:
        s = self.s
        link = s.link
        s.heartbeat(ControllerState.INIT)
        t_end = time.monotonic() + 10.0
        while not (link.state[0] in (DriveState.IDLE, DriveState.ARMED) and link.seen[1]):
            if time.monotonic() > t_end:
                states = ", ".join(
                    f"DRV{i + 1} {link.state[i].name if link.seen[i] else 'silent'}" for i in (0, 1)
                )
                raise JogStop(f"drives not IDLE within 10 s ({states})")
            self.reading()
            s.cycle(None, None)
        s.heartbeat(ControllerState.READY)
        while link.state[0] is not DriveState.ARMED:
            if time.monotonic() > t_end:
                raise JogStop("drive 1 not ARMED within 10 s")
            self.reading()
            s.cycle(0.0, None)
        rd = self.reading()
        self.theta0 = rd.theta
        self.r.start_rad = rd.theta
        s.heartbeat(ControllerState.RUNNING)  # the emulator's brake lets go

    def sign1(self) -> None:
        tau = self.lim.torque_nm
        t0 = None
        while True:
            rd = self.reading()
            if t0 is None:
                t0 = rd.t
            el = rd.t - t0
            moved = rd.theta - self.theta0
            if abs(moved) >= 0.2 * self.lim.envelope_rad or el > 0.6:
                self.r.moved[1] = moved
                return
            self.s.cycle(tau * min(1.0, el / 0.03), None)

    def hold(
        self, seconds: float, sign1: float, tau2: Callable[[float], float | None]
    ) -> list[_Reading]:
        out: list[_Reading] = []
        t0 = None
        while True:
            rd = self.reading()
            t0 = rd.t if t0 is None else t0
            if rd.t - t0 > seconds:
                return out
            out.append(rd)
            self.s.cycle(self.pd(rd, sign1), tau2(rd.t - t0))

    def sign2(self, sign1: float) -> None:
        self.hold(0.6, sign1, lambda _t: None)
        before = self.hold(0.15, sign1, lambda _t: 0.0)
        push = 0.5 * self.lim.torque_nm
        during = self.hold(0.3, sign1, lambda t: push * min(1.0, t / 0.03))
        base = statistics.fmean(r.theta for r in _tail(before, 0.1))
        moved = statistics.fmean(r.theta for r in _tail(during, 0.1)) - base
        self.r.moved[2] = moved
        self.hold(0.3, sign1, lambda _t: None)

    def gap(self, repeats: int) -> None:
        tau = self.lim.torque_nm
        for _ in range(repeats):
            held = self.dual_hold(0.8, self.sc.controller.bias_nm)
            # Where the load would have gone without the step: a line through the
            # hold's last 30 ms (its residual motion), plus free fall below.
            tail = _tail(held, 0.03)
            slope, theta_h = np.polyfit(
                [r.t - tail[-1].t for r in tail], [r.theta for r in tail], 1
            )
            t_last = tail[-1].t
            direction = -1.0  # drive 1's rotor leaves its positive flank for the negative one
            a_g = self.g * math.sin(theta_h) / (self.j + self.jm)
            t_step = self.s.cycle(direction * tau, None)
            times, excess = [], []
            while True:
                rd = self.reading()
                t = rd.t - t_step
                if t > 0:
                    times.append(t)
                    free = 0.5 * a_g * t * t
                    line = theta_h + slope * (rd.t - t_last)
                    excess.append(direction * (rd.theta - line - free))
                # Enough after the hit for the fit, and back to the hold well inside the envelope.
                if (excess and excess[-1] > GAP_STEP_TRAVEL_RAD) or t > 0.2:
                    break
                self.s.cycle(direction * tau, None)
            # The fit runs after the jog: a stall here would trip the drives' watchdog.
            self.r.gap_traces.append((times, excess))

    def dual_hold(self, seconds: float, b: float) -> list[_Reading]:
        """Both drives, as the controller allocates: tau_1 - tau_2 = u, min(tau_1, tau_2) = b."""
        out: list[_Reading] = []
        t0 = None
        while True:
            rd = self.reading()
            t0 = rd.t if t0 is None else t0
            if rd.t - t0 > seconds:
                return out
            out.append(rd)
            u = self.pd(rd, 1.0)
            self.s.cycle(b + max(u, 0.0), b + max(-u, 0.0))

    def preload(self) -> None:
        bias = self.sc.controller.bias_nm
        count_rad = TWO_PI / self.s.cpr
        for b in (bias, bias / 2, bias / 4, bias / 8):
            angles = [r.theta for r in _tail(self.dual_hold(0.8, b), 0.3)]
            self.r.preload_holds[b] = still(angles, count_rad)
            self.r.preload_stats[f"{b:g}"] = (
                statistics.fmean(angles) - self.theta0 if angles else math.nan,
                statistics.pstdev(angles) / count_rad if len(angles) > 1 else math.nan,
            )


def _tail(readings: list[_Reading], seconds: float) -> list[_Reading]:
    """The readings of the last ``seconds`` (bus time): the same window at any loop rate."""
    if not readings:
        return readings
    start = readings[-1].t - seconds
    return [r for r in readings if r.t > start]


def run_jog(
    session: BusSession, scenario: Scenario, limits: JogLimits, gap_repeats: int = 3
) -> JogResult:
    """The whole jog; the drives are DISABLEd at the end whatever happens."""
    jog = _Jog(session, scenario, limits)
    gc_was = gc.isenabled()
    gc.disable()  # a collection in the middle of a step is a stall the drives see
    try:
        jog.arm()
        jog.sign1()
        m1 = jog.r.moved[1]
        if m1 is None or abs(m1) < 0.01 * limits.envelope_rad:
            return jog.r
        sign1 = math.copysign(1.0, m1)
        jog.sign2(sign1)
        m2 = jog.r.moved[2]
        if sign1 > 0 and m2 is not None and m2 < 0:
            jog.gap(gap_repeats)
            jog.preload()
    except JogStop as exc:
        jog.r.stopped = str(exc)
    finally:
        session.disarm()
        if gc_was:
            gc.enable()
    model = GapModel.of(scenario, limits.torque_nm)
    for times, excess in jog.r.gap_traces:
        try:
            alpha, tf = estimate_gap(model, times, excess)
        except ValueError:
            continue
        jog.r.gaps.append(alpha)
        jog.r.flights_s.append(tf)
    return jog.r


def judge_jog(r: JogResult, scenario: Scenario, limits: JogLimits) -> list[Item]:
    items = [
        judge_sign(1, r.moved[1], limits.envelope_rad),
        judge_sign(2, r.moved[2], limits.envelope_rad),
    ]
    items.append(judge_gap(r.gaps, scenario.plant.backlash_half_gap_rad, GAP_TOLERANCE))
    items.append(judge_preload(r.preload_holds, scenario.controller.bias_nm))
    if r.stopped is not None:
        items.append(
            Item(
                "jog",
                Verdict.FAIL,
                "stopped early",
                f"jog stopped: {r.stopped}",
                {"stopped": r.stopped},
            )
        )
    return items

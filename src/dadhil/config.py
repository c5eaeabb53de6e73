"""Scenario files: TOML loaded once into frozen, validated dataclasses.

A scenario describes one experiment end to end: the truth plant (the rig the
emulator plays), the drives and encoder, the loop rate and command delay, the
reference, disturbance events and the controller design. Scenarios ship inside
the package (``--scenario paper``) or come from a file path; a file may name a
``base`` scenario and override only the keys it gives.

Everything is validated here, at the edge, so that the pure core never sees an
out-of-range value. An invalid file raises :class:`~dadhil.errors.ConfigError`
whose message names the file, the key, the value and what is allowed. Unknown
keys are errors too: a typo must not silently fall back to a default.

Units are SI and named in the key (``_s``, ``_nm``, ``_rad``...). Torques are
motor-side unless the key says ``load``; angles are load-side.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, get_type_hints

from dadhil.errors import ConfigError
from dadhil.files import read_text

INF = math.inf

ANGLE_SOURCES = ("load", "motor", "motor1")
"""``[drive] angle_source``: the load encoder, the mean of both motors, motor 1 alone."""


def _rng(lo: float = -INF, hi: float = INF, *, lo_open: bool = False, hi_open: bool = False):
    """Field metadata: the allowed closed (or open) interval of a number."""
    return {"range": (lo, hi, lo_open, hi_open)}


def _choices(*options: str):
    return {"choices": options}


def _num(default: float, lo: float = -INF, hi: float = INF, **kw: bool) -> Any:
    return field(default=default, metadata=_rng(lo, hi, **kw))


def _pos(default: float) -> Any:
    """A strictly positive number."""
    return _num(default, 0.0, INF, lo_open=True)


def _nonneg(default: float) -> Any:
    return _num(default, 0.0, INF)


@dataclass(frozen=True)
class PlantConfig:
    """Truth plant, load side, SI (docs/design.md §2).

    The pendulum's inertia about the pivot is ``load_inertia_kg_m2 +
    mass_kg * com_distance_m**2`` (gear, shaft and rod, plus the bob as a point
    mass); gravity acts as ``mass_kg * gravity_m_s2 * com_distance_m * sin(theta)``.
    """

    orientation: str = field(default="inverted", metadata=_choices("inverted", "hanging"))
    mass_kg: float = _nonneg(0.2)
    com_distance_m: float = _nonneg(0.25)
    load_inertia_kg_m2: float = _pos(0.02)
    load_viscous_nms: float = _nonneg(0.002)
    gravity_m_s2: float = _num(9.81, 0.0, 100.0)
    gear_ratio: float = _pos(10.0)
    backlash_half_gap_rad: float = _num(0.02, 0.0, 0.5)
    mesh_stiffness_nm_rad: float = _pos(2000.0)
    mesh_damping_nms_rad: float = _nonneg(0.5)
    motor_inertia_kg_m2: float = _pos(2e-5)
    motor_viscous_nms: float = _nonneg(1e-5)
    preload_friction_s_rad: float = _nonneg(0.01)
    initial_angle_rad: float = _num(0.1, -math.pi, math.pi)
    initial_velocity_rad_s: float = _num(0.0, -100.0, 100.0)
    step_s: float = _num(1e-4, 1e-6, 1e-3)


@dataclass(frozen=True)
class DriveConfig:
    """What the drive firmware enforces whatever it is commanded (motor side), and its protocol.

    ``profile``: ``dadhil`` (our DBC with E2E, ``dbc/dadhil.dbc``) or ``odrive``
    (ODrive CAN Simple 0.6, ``dbc/odrive-cansimple.dbc``, drive 1 and drive 2 at
    the node IDs ``odrive_node1`` / ``odrive_node2``); the load encoder is our
    ENC_POS node with either.

    ``angle_source``: where the controller's measured load angle comes from
    (docs/design.md §4.8). ``load``: the load encoder (ENC_POS), with either
    profile. With ``odrive`` only, the axes' Get_Encoder_Estimates (motor side,
    divided by ``plant.gear_ratio``, drive 2 mirrored): ``motor``, the mean of
    both rotors (the preload holds them on opposite flanks, so the mean cancels
    the half gap; dual drive only), or ``motor1``, drive 1's rotor alone (off by
    the half gap). Either needs the estimates at the loop rate.
    """

    current_lag_s: float = _num(5e-4, 0.0, 0.1)
    torque_limit_nm: float = _pos(0.5)
    slew_limit_nm_s: float = _pos(2000.0)
    profile: str = field(default="dadhil", metadata=_choices("dadhil", "odrive"))
    odrive_node1: int = field(default=1, metadata=_rng(0, 63))
    odrive_node2: int = field(default=2, metadata=_rng(0, 63))
    angle_source: str = field(default="load", metadata=_choices(*ANGLE_SOURCES))


@dataclass(frozen=True)
class BusConfig:
    """The rig's CAN bus as python-can opens it: a rig file's defaults of ``-i``, ``-c``,
    ``-b`` and ``--bus-kwargs`` (given on the command line, those win).

    Empty strings and ``bitrate = 0`` mean "not given" (then python-can's own
    configuration, ``~/.canrc`` or ``CAN_INTERFACE``, decides). ``kwargs`` are
    ``KEY=VALUE`` strings as ``--bus-kwargs`` takes them, e.g.
    ``["sleep_after_open=0.1", "tty_baudrate=115200"]`` for an slcan adapter.
    """

    interface: str = ""
    channel: str = ""
    bitrate: int = field(default=0, metadata=_rng(0, 100_000_000))
    kwargs: tuple[str, ...] = ()


@dataclass(frozen=True)
class EncoderConfig:
    counts_per_rev: int = field(default=16384, metadata=_rng(16, 2**31))
    noise_rad: float = _num(0.0, 0.0, 0.1)


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = _num(1000.0, 10.0, 20000.0)
    command_delay_s: float = _num(0.001, 0.0, 0.1)


@dataclass(frozen=True)
class ReferenceConfig:
    """r(t) = offset + amplitude * shape(t - start), zero before ``start_s``.

    ``sine``: sin(2 pi f t); ``step``: 1 from ``start_s`` on; ``constant``: offset only.
    """

    kind: str = field(default="sine", metadata=_choices("sine", "step", "constant"))
    amplitude_rad: float = _num(0.5, -math.pi, math.pi)
    frequency_hz: float = _num(0.5, 0.0, 50.0)
    offset_rad: float = _num(0.0, -math.pi, math.pi)
    start_s: float = _nonneg(0.0)


@dataclass(frozen=True)
class DisturbanceEvent:
    """An unknown load-torque step (load side, N m) applied at ``time_s``."""

    kind: str = field(default="load_step", metadata=_choices("load_step"))
    time_s: float = _nonneg(5.0)
    torque_nm: float = _num(0.2, -10.0, 10.0)


@dataclass(frozen=True)
class ControllerConfig:
    """Design choices of the controller (docs/design.md §3).

    Poles are continuous-time (rad/s) and are mapped to z = exp(p T) at the
    loop rate. ``regulator_poles`` places the two poles of the pendulum state;
    the one-cycle delay state gets ``delay_pole``. ``model = "paper"`` lumps
    gravity into the disturbance d as the paper does; ``"linearized"`` puts the
    linearized gravity stiffness into A and leaves only its nonlinear remainder
    and the load to the observer.
    """

    drive: str = field(default="dual", metadata=_choices("dual", "single"))
    observer: str = field(default="luenberger", metadata=_choices("luenberger", "kalman", "none"))
    law: str = field(default="regulator", metadata=_choices("regulator", "pid"))
    model: str = field(default="paper", metadata=_choices("paper", "linearized"))
    gain_design: str = field(default="place", metadata=_choices("place", "lqr"))
    bias_nm: float = _num(0.05, 0.0, 10.0)
    regulator_poles: tuple[float, ...] = (-20.0, -22.0)
    delay_pole: float = _num(-300.0, -1e5, 0.0, hi_open=True)
    observer_poles: tuple[float, ...] = (-60.0, -65.0, -70.0, -75.0)
    lqr_state_weights: tuple[float, ...] = (1e4, 1.0)
    lqr_input_weight: float = _pos(1.0)
    kalman_disturbance_psd: float = _pos(1.0)
    kalman_accel_psd: float = _nonneg(0.0)
    kalman_settle_tol: float = _num(1e-6, 0.0, 1.0, lo_open=True)
    pid_bandwidth_rad_s: float = _num(0.0, 0.0, 1e4)
    pid_derivative_filter_rad_s: float = _pos(300.0)


@dataclass(frozen=True)
class EmulatorConfig:
    """Drive firmware behaviour the emulator plays (docs/design.md §4.6)."""

    boot_delay_s: float = _num(0.2, 0.0, 10.0)
    command_watchdog_s: float = _num(0.05, 0.001, 10.0)
    heartbeat_watchdog_s: float = _num(0.35, 0.01, 60.0)
    timing: str = field(default="realtime", metadata=_choices("realtime", "lockstep"))


@dataclass(frozen=True)
class ProtocolConfig:
    """E2E rules every receiving node applies (docs/design.md §4.3).

    A counter step of 2 to ``max_counter_jump`` means frames were lost and is
    accepted; a larger one is rejected. ``e2e_burst`` rejected frames within
    ``e2e_window_s`` are a protocol failure of the bus: the node goes SAFE.
    """

    max_counter_jump: int = field(default=3, metadata=_rng(1, 14))
    e2e_burst: int = field(default=5, metadata=_rng(1, 1000))
    e2e_window_s: float = _num(0.1, 0.001, 10.0)


@dataclass(frozen=True)
class LimitsConfig:
    """What the controller node believes of its sensor, checked every RUNNING cycle.

    A rig's encoder can fail in ways no CRC sees (stuck, offset, noisy). Each
    rule below enters SAFE with its own cause (docs/design.md §4.5); the defaults
    trip on none of the packaged scenarios, their ``[best]`` designs, 2 mrad of
    encoder noise or the emulator's delay faults (tests/unit/test_limits.py).

    * a reading that moves more than ``max_speed_rad_s`` allows in the periods
      since the last one, plus ``jump_margin_rad`` (noise, quantization);
    * an observer innovation (reading minus prediction) beyond
      ``innovation_rad`` for ``innovation_s`` in a row;
    * a reading that does not change for ``stuck_s`` while the commanded net
      torque stays at or above ``stuck_torque_fraction`` of what the drives can give;
    * a reading outside ``angle_limit_rad`` (the position envelope), or a
      tracking error beyond ``tracking_error_rad``.
    """

    max_speed_rad_s: float = _num(20.0, 0.1, 1e4, lo_open=True)
    jump_margin_rad: float = _num(0.02, 0.0, 1.0)
    innovation_rad: float = _num(0.05, 0.0, 10.0, lo_open=True)
    innovation_s: float = _num(0.02, 0.0, 10.0, lo_open=True)
    stuck_s: float = _num(0.05, 0.0, 10.0, lo_open=True)
    stuck_torque_fraction: float = _num(0.8, 0.0, 1.0, lo_open=True)
    angle_limit_rad: float = _num(1.5, 0.0, 100.0, lo_open=True)
    tracking_error_rad: float = _num(0.5, 0.0, 100.0, lo_open=True)


FAULTS: dict[str, tuple[str, str]] = {
    # kind: (what it does, with the keys it reads; an example of its --fault form)
    "drop": (
        "each frame of message lost with probability",
        "drop:message=ENC_POS,probability=0.01",
    ),
    "delay": (
        "frames of message sent delay_s late (+ uniform jitter_s)",
        "delay:message=ENC_POS,delay_s=0.0005,jitter_s=0.0005",
    ),
    "corrupt_crc": (
        "CRC byte of message flipped with probability",
        "corrupt_crc:message=DRV1_STATUS,probability=0.01",
    ),
    "counter_freeze": (
        "alive counter of message stops from start_s for duration_s",
        "counter_freeze:message=ENC_POS,start_s=2,duration_s=0.05",
    ),
    "encoder_stuck": (
        "position frozen from start_s for duration_s",
        "encoder_stuck:start_s=2,duration_s=1",
    ),
    "encoder_noise": (
        "Gaussian noise of value rad (standard deviation) from start_s for duration_s",
        "encoder_noise:value=0.001",
    ),
    "encoder_offset": (
        "reading offset by value rad from start_s for duration_s",
        "encoder_offset:value=3,start_s=2",
    ),
    "drive_fault": (
        "drive (1 or 2) faults with the DBC fault bit fault at start_s",
        "drive_fault:drive=1,start_s=1,fault=OVERTEMP",
    ),
    "backlash_growth": (
        "the half gap grows by value rad/s from start_s (wear)",
        "backlash_growth:value=0.002,start_s=1",
    ),
    "bus_silence": (
        "the emulator sends nothing from start_s for duration_s",
        "bus_silence:start_s=2,duration_s=0.1",
    ),
}
"""The fault kinds of ``[[fault]]`` tables and ``--fault``; times from the release (s),
``duration_s = 0``: until the end."""
FAULT_KINDS = tuple(FAULTS)


def fault_help() -> str:
    """The fault kinds and an example of each, for ``--help`` and errors."""
    width = max(len(k) for k in FAULTS)
    lines = ["fault kinds (--fault KIND:key=value,..., or a [[fault]] table):"]
    for kind, (what, example) in FAULTS.items():
        lines.append(f"  {kind:<{width}}  {what}")
        lines.append(f"  {'':<{width}}  e.g. --fault {example}")
    return "\n".join(lines)


@dataclass(frozen=True)
class FaultConfig:
    """One injected fault (``[[fault]]`` tables); which fields matter depends on ``kind``.

    Times are from the start of the run; ``duration_s = 0`` means until the end.
    Random choices draw from the scenario seed, so a run is reproducible.
    """

    kind: str = field(default="drop", metadata=_choices(*FAULT_KINDS))
    message: str = ""
    probability: float = _num(0.0, 0.0, 1.0)
    start_s: float = _nonneg(0.0)
    duration_s: float = _nonneg(0.0)
    delay_s: float = _num(0.0, 0.0, 10.0)
    jitter_s: float = _num(0.0, 0.0, 10.0)
    value: float = _num(0.0, -10.0, 10.0)
    drive: int = field(default=1, metadata=_rng(1, 2))
    fault: str = "INTERNAL"

    def active(self, t: float) -> bool:
        if t < self.start_s:
            return False
        return self.duration_s == 0.0 or t < self.start_s + self.duration_s


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    seed: int
    plant: PlantConfig
    drive: DriveConfig
    encoder: EncoderConfig
    loop: LoopConfig
    reference: ReferenceConfig
    disturbances: tuple[DisturbanceEvent, ...]
    controller: ControllerConfig
    best: dict[str, Any]
    source: str
    emulator: EmulatorConfig = EmulatorConfig()
    protocol: ProtocolConfig = ProtocolConfig()
    limits: LimitsConfig = LimitsConfig()
    faults: tuple[FaultConfig, ...] = ()
    bus: BusConfig = BusConfig()
    design: dict[str, dict[str, Any]] = field(default_factory=dict)

    def for_design(self) -> Scenario:
        """The scenario as the controller is designed for it: ``[design.SECTION]`` keys
        (the model the designer believes: plant, loop, encoder, drive) in place of the
        truth's. Without a ``[design]`` table, the scenario itself."""
        if not self.design:
            return self
        changes = {
            key: _build(
                _SECTIONS[key],
                {**_as_table(getattr(self, key)), **table},
                self.source,
                f"design.{key}",
            )
            for key, table in self.design.items()
        }
        return dataclasses.replace(self, design={}, **changes)

    def with_values(self, values: dict[str, float], source: str | None = None) -> Scenario:
        """A copy with these dotted keys set (``plant.gear_ratio``, ``loop.command_delay_s``,
        ``disturbance[0].torque_nm``), validated as a file would be (``source`` names it
        in errors). Load steps are kept in time order afterwards, as a file loads them."""
        where = self.source if source is None else source
        sections: dict[str, dict[str, float]] = {}
        events = [_as_table(ev) for ev in self.disturbances]
        for key, value in values.items():
            match = EVENT_KEY.match(key)
            section, _, name = key.partition(".")
            if match and int(match.group(1)) < len(events):
                events[int(match.group(1))][match.group(2)] = value
            elif section in _SECTIONS and name:
                sections.setdefault(section, {})[name] = value
            else:
                raise ConfigError(f"{where}: unknown key {key}")
        changes: dict[str, Any] = {
            section: _build(
                _SECTIONS[section], {**_as_table(getattr(self, section)), **table}, where, section
            )
            for section, table in sections.items()
        }
        if any(EVENT_KEY.match(k) for k in values):
            built = [
                _build(DisturbanceEvent, ev, where, f"disturbance[{i}]")
                for i, ev in enumerate(events)
            ]
            changes["disturbances"] = tuple(sorted(built, key=lambda e: e.time_s))
        out = dataclasses.replace(self, **changes)
        _check_consistency(out)
        return out

    def with_controller(self, **changes: Any) -> Scenario:
        """A copy with controller fields replaced (validated like a file)."""
        merged = {**_as_table(self.controller), **changes}
        ctrl = _build(ControllerConfig, merged, self.source, "controller")
        scenario = dataclasses.replace(self, controller=ctrl)
        _check_consistency(scenario)
        return scenario

    def with_loop(self, *, rate_hz: float | None = None) -> Scenario:
        """A copy at another loop rate (validated like a file; None: unchanged).

        The command delay is kept unless it is longer than the new period, which
        it then becomes (the delay-aware design supports at most one period).
        """
        if rate_hz is None:
            return self
        changes: dict[str, Any] = {"rate_hz": rate_hz}
        if isinstance(rate_hz, int | float) and not isinstance(rate_hz, bool) and rate_hz > 0:
            changes["command_delay_s"] = min(self.loop.command_delay_s, 1.0 / rate_hz)
        loop = _build(LoopConfig, {**_as_table(self.loop), **changes}, self.source, "loop")
        scenario = dataclasses.replace(self, loop=loop)
        _check_consistency(scenario)
        return scenario

    def with_rate_option(self, rate_hz: float | None) -> Scenario:
        """:meth:`with_loop` for a command line's ``--rate HZ``: the error names the option."""
        try:
            return self.with_loop(rate_hz=rate_hz)
        except ConfigError as exc:
            if exc.key == "loop.rate_hz":
                raise exc.as_option("--rate") from None
            raise ConfigError(f"--rate {rate_hz:g}: {exc}") from None

    def with_drive(self, **changes: Any) -> Scenario:
        """A copy with ``[drive]`` fields replaced (validated like a file)."""
        merged = {**_as_table(self.drive), **changes}
        scenario = dataclasses.replace(
            self, drive=_build(DriveConfig, merged, self.source, "drive")
        )
        _check_consistency(scenario)
        return scenario

    def with_emulator(self, **changes: Any) -> Scenario:
        """A copy with ``[emulator]`` fields replaced (validated like a file)."""
        merged = {**_as_table(self.emulator), **changes}
        return dataclasses.replace(
            self, emulator=_build(EmulatorConfig, merged, self.source, "emulator")
        )

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def preload_nm(self) -> float:
        """Drive torque both motors push at t = 0: the bias for a dual drive, else none."""
        c = self.controller
        return c.bias_nm if c.drive == "dual" else 0.0

    def load_torque_nm(self, t: float) -> float:
        """External load torque (load side, N m) at scenario time ``t``: the steps so far.

        A step acts from the first sample at or after its time (1e-12 s tolerance
        for times that are sums of periods).
        """
        return float(sum((ev.torque_nm for ev in self.disturbances if t >= ev.time_s - 1e-12), 0.0))


_SECTIONS: dict[str, type] = {
    "plant": PlantConfig,
    "drive": DriveConfig,
    "encoder": EncoderConfig,
    "loop": LoopConfig,
    "reference": ReferenceConfig,
    "controller": ControllerConfig,
    "emulator": EmulatorConfig,
    "protocol": ProtocolConfig,
    "limits": LimitsConfig,
    "bus": BusConfig,
}
_TOP_KEYS = {
    "name", "description", "duration_s", "seed", "base", "disturbance", "best", "fault", "design",
}  # fmt: skip
EVENT_KEY = re.compile(r"^disturbance\[(\d+)\]\.(time_s|torque_nm)$")
"""A load step's key in :meth:`Scenario.with_values`: ``disturbance[INDEX].FIELD``."""
DESIGN_SECTIONS = ("plant", "loop", "encoder", "drive")
"""The sections a ``[design]`` table may override: what the controller design reads."""


def _as_table(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def _check_value(cls: type, f: dataclasses.Field[Any], hint: Any, value: Any, where: str) -> Any:
    key = f"{where}.{f.name}"
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError("expected a number", key=key, value=value)
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError("must be finite", key=key, value=value)
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError("expected an integer", key=key, value=value)
    elif hint is str:
        if not isinstance(value, str):
            raise ConfigError("expected a string", key=key, value=value)
    elif hint == tuple[str, ...]:
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
            raise ConfigError("expected a list of strings", key=key, value=value)
        value = tuple(value)
    elif hint == tuple[float, ...]:
        if not isinstance(value, list | tuple) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        ):
            raise ConfigError("expected a list of numbers", key=key, value=value)
        value = tuple(float(v) for v in value)
    rng = f.metadata.get("range")
    if rng is not None:
        lo, hi, lo_open, hi_open = rng
        bad = value < lo or value > hi or (lo_open and value == lo) or (hi_open and value == hi)
        if bad:
            left = "(" if lo_open else "["
            right = ")" if hi_open else "]"
            raise ConfigError(
                f"out of range, allowed {left}{lo:g}, {hi:g}{right}", key=key, value=value
            )
    choices = f.metadata.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"must be one of {', '.join(choices)}", key=key, value=value)
    return value


def _build(cls: type, table: Any, source: str, where: str) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{where}] must be a table")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(
            f"{source}: unknown key {where}.{unknown[0]} (allowed: {', '.join(sorted(fields))})"
        )
    values: dict[str, Any] = {}
    for name, value in table.items():
        try:
            values[name] = _check_value(cls, fields[name], hints[name], value, where)
        except ConfigError as exc:
            raise exc.at(source) from None
    return cls(**values)


def build_fault(table: Any, source: str, where: str = "fault") -> FaultConfig:
    """One ``[[fault]]`` table (or its command-line form) validated like a scenario file."""
    fault: FaultConfig = _build(FaultConfig, table, source, where)
    needs_message = fault.kind in ("drop", "delay", "corrupt_crc", "counter_freeze")
    if needs_message and not fault.message:
        raise ConfigError(f"{source}: {where}.message: kind {fault.kind!r} needs a message name")
    return fault


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped inside the package."""
    root = resources.files("dadhil.scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _read_raw(name_or_path: str, seen: tuple[str, ...] = ()) -> tuple[dict[str, Any], str]:
    path = Path(name_or_path)
    if name_or_path.endswith(".toml") or path.exists():
        source = str(path)
        text = read_text(path, "scenario file")
    else:
        names = builtin_scenarios()
        if name_or_path not in names:
            raise ConfigError(
                f"unknown scenario {name_or_path!r}: not a file, and not one of {', '.join(names)}"
            )
        source = f"scenario:{name_or_path}"
        text = (resources.files("dadhil.scenarios") / f"{name_or_path}.toml").read_text("utf-8")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: invalid TOML ({exc})") from None
    base = raw.pop("base", None)
    if base is not None:
        if not isinstance(base, str):
            raise ConfigError(f"{source}: base = {base!r}: expected a scenario name")
        if base in seen:
            raise ConfigError(f"{source}: base = {base!r}: scenarios inherit in a circle")
        parent, _ = _read_raw(base, (*seen, base))
        parent.pop("name", None)
        raw = _merge(parent, raw)
    return raw, source


def load_scenario(name_or_path: str) -> Scenario:
    """Load a packaged scenario by name, or a scenario file by path."""
    raw, source = _read_raw(name_or_path)
    unknown = sorted(set(raw) - _TOP_KEYS - set(_SECTIONS))
    if unknown:
        allowed = ", ".join(sorted(_TOP_KEYS - {"base"} | set(_SECTIONS)))
        raise ConfigError(f"{source}: unknown key {unknown[0]} (allowed: {allowed})")
    sections = {key: _build(cls, raw.get(key, {}), source, key) for key, cls in _SECTIONS.items()}
    events_raw = raw.get("disturbance", [])
    if not isinstance(events_raw, list):
        raise ConfigError(f"{source}: disturbance must be an array of tables ([[disturbance]])")
    events = tuple(
        _build(DisturbanceEvent, ev, source, f"disturbance[{i}]") for i, ev in enumerate(events_raw)
    )
    faults_raw = raw.get("fault", [])
    if not isinstance(faults_raw, list):
        raise ConfigError(f"{source}: fault must be an array of tables ([[fault]])")
    faults = tuple(build_fault(f, source, f"fault[{i}]") for i, f in enumerate(faults_raw))
    duration = raw.get("duration_s", 10.0)
    if (
        isinstance(duration, bool)
        or not isinstance(duration, int | float)
        or not (0.0 < duration <= 3600.0)
    ):
        raise ConfigError(f"{source}: duration_s = {duration!r}: expected a number in (0, 3600]")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{source}: seed = {seed!r}: expected a non-negative integer")
    best = raw.get("best", {})
    if not isinstance(best, dict):
        raise ConfigError(f"{source}: [best] must be a table of controller keys")
    design = raw.get("design", {})
    if not isinstance(design, dict) or not all(isinstance(v, dict) for v in design.values()):
        raise ConfigError(f"{source}: [design] must hold tables ([design.plant], ...)")
    unknown_design = sorted(set(design) - set(DESIGN_SECTIONS))
    if unknown_design:
        raise ConfigError(
            f"{source}: unknown section design.{unknown_design[0]} "
            f"(allowed: {', '.join(DESIGN_SECTIONS)})"
        )
    scenario = Scenario(
        name=str(raw.get("name", Path(name_or_path).stem)),
        description=str(raw.get("description", "")),
        duration_s=float(duration),
        seed=seed,
        disturbances=tuple(sorted(events, key=lambda e: e.time_s)),
        best=dict(best),
        source=source,
        faults=faults,
        design={k: dict(v) for k, v in design.items() if v},
        **sections,
    )
    _check_consistency(scenario)
    _check_consistency(scenario.for_design())  # validate [design] now, and its sections
    if best:
        scenario.with_controller(**best)  # validate [best] now, not at compare time
    return scenario


def _check_consistency(s: Scenario) -> None:
    """Cross-field rules no single field can state."""
    if s.drive.profile == "odrive" and s.drive.odrive_node1 == s.drive.odrive_node2:
        raise ConfigError(
            f"{s.source}: drive.odrive_node2 = {s.drive.odrive_node2}: the two drives need "
            "different ODrive node IDs",
            key="drive.odrive_node2",
            value=s.drive.odrive_node2,
        )
    c = s.controller
    source = s.drive.angle_source
    if source != "load" and s.drive.profile != "odrive":
        raise ConfigError(
            "a motor-side angle needs the odrive profile (its Get_Encoder_Estimates); "
            f'drive.profile is "{s.drive.profile}"',
            key="drive.angle_source",
            value=source,
            source=s.source,
        )
    if source == "motor" and c.drive != "dual":
        raise ConfigError(
            "the mean of both motors needs the dual drive (a disabled motor 2 floats in "
            'its gap); use "motor1" or "load" with controller.drive = "single"',
            key="drive.angle_source",
            value=source,
            source=s.source,
        )
    ref = s.reference
    reach = abs(ref.offset_rad) + (abs(ref.amplitude_rad) if ref.kind != "constant" else 0.0)
    envelope = s.limits.angle_limit_rad
    if reach >= envelope:
        raise ConfigError(
            f"{s.source}: limits.angle_limit_rad = {envelope:g}: the reference reaches "
            f"{reach:g} rad; the envelope must contain it"
        )
    if abs(s.plant.initial_angle_rad) >= envelope:
        raise ConfigError(
            f"{s.source}: limits.angle_limit_rad = {envelope:g}: the initial angle "
            f"{s.plant.initial_angle_rad:g} rad is outside it"
        )
    if c.drive == "dual" and c.bias_nm >= s.drive.torque_limit_nm:
        raise ConfigError(
            f"{s.source}: controller.bias_nm = {c.bias_nm:g}: must be below "
            f"drive.torque_limit_nm = {s.drive.torque_limit_nm:g}, or no net torque is left"
        )
    if c.drive == "dual" and c.bias_nm <= 0.0:
        raise ConfigError(f"{s.source}: controller.bias_nm must be > 0 for the dual drive")
    if len(c.regulator_poles) != 2 or any(p >= 0 for p in c.regulator_poles):
        raise ConfigError(
            f"{s.source}: controller.regulator_poles = {list(c.regulator_poles)}: "
            "expected two negative numbers (rad/s)"
        )
    if len(c.observer_poles) != 4 or any(p >= 0 for p in c.observer_poles):
        raise ConfigError(
            f"{s.source}: controller.observer_poles = {list(c.observer_poles)}: "
            "expected four negative numbers (rad/s)"
        )
    if len(c.lqr_state_weights) != 2 or any(w < 0 for w in c.lqr_state_weights):
        raise ConfigError(
            f"{s.source}: controller.lqr_state_weights: expected two non-negative numbers"
        )
    period = 1.0 / s.loop.rate_hz
    if period < 2 * s.plant.step_s * 0.999:
        raise ConfigError(
            f"{s.source}: loop.rate_hz = {s.loop.rate_hz:g}: the control period must be at "
            f"least two plant steps (plant.step_s = {s.plant.step_s:g})"
        )
    ratio = period / s.plant.step_s
    if abs(ratio - round(ratio)) > 1e-6:
        raise ConfigError(
            f"{s.source}: loop period {period:g} s is not a whole number of plant steps "
            f"(plant.step_s = {s.plant.step_s:g})"
        )
    if s.loop.command_delay_s > period * (1 + 1e-9):
        raise ConfigError(
            f"{s.source}: loop.command_delay_s = {s.loop.command_delay_s:g}: at most one "
            f"control period ({period:g} s) is supported by the delay-aware design"
        )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)  # repr round-trips floats exactly; TOML reads 1e-05
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def dump_scenario(scenario: Scenario) -> str:
    """The scenario as a self-contained TOML file: ``load_scenario`` of it gives it back.

    Every key is written (no ``base``), floats exactly, so a run can be
    reproduced from the file alone (another process, another day).
    """
    lines = [
        f"name = {_toml_value(scenario.name)}",
        f"description = {_toml_value(scenario.description)}",
        f"duration_s = {_toml_value(scenario.duration_s)}",
        f"seed = {_toml_value(scenario.seed)}",
    ]
    for key in _SECTIONS:
        lines += ["", f"[{key}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in _as_table(getattr(scenario, key)).items()]
    if scenario.best:
        lines += ["", "[best]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in scenario.best.items()]
    for key, table in scenario.design.items():
        lines += ["", f"[design.{key}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    for name, items in (("disturbance", scenario.disturbances), ("fault", scenario.faults)):
        for item in items:
            lines += ["", f"[[{name}]]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in _as_table(item).items()]
    return "\n".join(lines) + "\n"

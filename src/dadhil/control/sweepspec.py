"""Sweep specifications: which truth-plant and loop parameters vary, how, and how many runs.

A robustness study designs the controller once, for the scenario's nominal
model, and runs it on many truth plants drawn around that nominal. This module
is the pure core of such a study: it reads a spec (TOML, validated once, like a
scenario), draws the samples and builds the truth scenario of each. No clock,
no files beyond the spec it is handed, no engine: ``dadhil.app.sweep`` runs the
samples.

A spec::

    samples = 400               # Monte Carlo draws (grid: the product of ``points``)
    seed = 2025
    method = "monte_carlo"      # or "grid"
    designs = ["scenario", "best"]   # the [controller] table, [best], "pid"
    worst = 5                   # worst runs per design written as scenario files

    [vary."plant.load_inertia_kg_m2"]
    dist = "uniform"            # uniform | log_uniform | normal
    relative = [0.7, 1.3]       # multiples of the nominal value ...
    # absolute = [0.014, 0.026] # ... or values
    # normal: relative_sd = 0.1 (nominal * (1 + 0.1 z)) or absolute_sd = 0.002
    # grid: points = 5 (uniform: evenly spaced, log_uniform: geometrically)

A parameter is a scenario key: a number of ``[plant]`` (except ``step_s``),
``drive.current_lag_s``, ``drive.torque_limit_nm``, ``drive.slew_limit_nm_s``,
``encoder.noise_rad``, ``loop.command_delay_s``, or ``disturbance[i].time_s`` /
``disturbance[i].torque_nm`` of the scenario's i-th load step. Both ends of a
uniform range must be values the scenario allows; a normal draw outside the
allowed range is drawn again (a truncated normal).

Determinism: sample i draws its values from its own generator,
``SeedSequence(seed, spawn_key=(i, 0))``, and its scenario seed (the encoder
noise) from ``SeedSequence(seed, spawn_key=(i, 1))``. A sample is therefore a
function of (spec, i) alone: not of the batching, the engine or the worker
count.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np

from dadhil.config import (
    DESIGN_SECTIONS,
    EVENT_KEY,
    DisturbanceEvent,
    DriveConfig,
    EncoderConfig,
    LoopConfig,
    PlantConfig,
    Scenario,
)
from dadhil.errors import ConfigError
from dadhil.files import read_text

DISTRIBUTIONS = ("uniform", "log_uniform", "normal")
METHODS = ("monte_carlo", "grid")
DESIGNS = ("scenario", "best", "pid")
MAX_SAMPLES = 1_000_000
MAX_REDRAWS = 1000  # a truncated normal whose allowed range holds almost nothing is an error

_SECTION_TYPES: dict[str, type] = {
    "plant": PlantConfig,
    "drive": DriveConfig,
    "encoder": EncoderConfig,
    "loop": LoopConfig,
}
_EXCLUDED = {"plant.step_s", "loop.rate_hz", "drive.odrive_node1", "drive.odrive_node2"}

_TOP_KEYS = ("samples", "seed", "method", "designs", "worst", "vary")
_VARY_KEYS = ("dist", "relative", "absolute", "relative_sd", "absolute_sd", "points")

# The default study (dadhil sweep without --spec): what a rig is known to within.
DEFAULT_SPEC = """\
# dadhil sweep: the default robustness study (docs/design.md §8).
samples = 400
seed = 2025
method = "monte_carlo"
designs = ["scenario", "best"]
worst = 5

[vary."plant.load_inertia_kg_m2"]      # +-30 %
dist = "uniform"
relative = [0.7, 1.3]

[vary."plant.backlash_half_gap_rad"]   # half to twice the gap
dist = "log_uniform"
relative = [0.5, 2.0]

[vary."plant.mesh_stiffness_nm_rad"]   # a quarter of the stiffness up to nominal
dist = "log_uniform"
relative = [0.25, 1.0]

[vary."plant.load_viscous_nms"]        # load friction
dist = "log_uniform"
relative = [0.5, 2.0]

[vary."plant.preload_friction_s_rad"]  # preload-dependent friction
dist = "log_uniform"
relative = [0.5, 2.0]

[vary."drive.current_lag_s"]           # drive current-loop lag
dist = "log_uniform"
relative = [0.5, 2.0]

[vary."loop.command_delay_s"]          # the design assumes one whole period (1 ms)
dist = "uniform"
absolute = [0.0003, 0.001]

[vary."encoder.noise_rad"]             # up to about half a count (sd)
dist = "uniform"
absolute = [0.0, 0.0002]

[vary."disturbance[0].torque_nm"]      # the load step's size ...
dist = "normal"
relative_sd = 0.25

[vary."disturbance[0].time_s"]         # ... and its time
dist = "uniform"
absolute = [3.0, 7.0]
"""


@dataclass(frozen=True)
class Parameter:
    """One varied scenario key and its distribution.

    ``low``/``high``: the uniform or log-uniform bounds, ``sd`` the normal's
    standard deviation, each a multiple of the nominal value when ``relative``.
    ``points``: the grid's number of values (0 outside a grid).
    """

    key: str
    dist: str
    relative: bool
    low: float = 0.0
    high: float = 0.0
    sd: float = 0.0
    points: int = 0

    def bounds(self, nominal: float) -> tuple[float, float]:
        """The uniform / log-uniform interval in the key's units."""
        scale = nominal if self.relative else 1.0
        return self.low * scale, self.high * scale

    def draw(self, rng: np.random.Generator, nominal: float, allowed: _Allowed) -> float:
        """One value for the key; a normal draw outside ``allowed`` is drawn again."""
        if self.dist == "normal":
            spread = self.sd * abs(nominal) if self.relative else self.sd
            for _ in range(MAX_REDRAWS):
                value = float(nominal + spread * rng.standard_normal())
                if allowed.contains(value):
                    return value
            raise ConfigError(
                f"the normal around {nominal:g} (sd {spread:g}) falls outside "
                f"{allowed} {MAX_REDRAWS} times in a row",
                key=f"vary.{self.key}",
                value=self.sd,
            )
        lo, hi = self.bounds(nominal)
        if self.dist == "log_uniform":
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        return float(rng.uniform(lo, hi))

    def grid(self, nominal: float) -> list[float]:
        lo, hi = self.bounds(nominal)
        if self.points == 1:
            return [lo]
        if self.dist == "log_uniform":
            return [float(v) for v in np.geomspace(lo, hi, self.points)]
        return [float(v) for v in np.linspace(lo, hi, self.points)]


@dataclass(frozen=True)
class _Allowed:
    """The interval a scenario key accepts (from the config field's metadata)."""

    lo: float
    hi: float
    lo_open: bool
    hi_open: bool

    def contains(self, v: float) -> bool:
        if v < self.lo or v > self.hi:
            return False
        return not ((self.lo_open and v == self.lo) or (self.hi_open and v == self.hi))

    def __str__(self) -> str:
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"{left}{self.lo:g}, {self.hi:g}{right}"


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec (see the module docstring for the file)."""

    source: str
    method: str
    samples: int
    seed: int
    designs: tuple[str, ...]
    vary: tuple[Parameter, ...]
    worst: int
    text: str  # the spec as read, kept beside the results

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(p.key for p in self.vary)


@dataclass(frozen=True)
class Sample:
    """One truth plant: the values of the spec's keys (spec order) and its scenario seed."""

    index: int
    seed: int
    values: tuple[float, ...]


def parameter_keys(scenario: Scenario) -> list[str]:
    """Every key a spec may vary for this scenario."""
    keys = []
    for section, cls in _SECTION_TYPES.items():
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            key = f"{section}.{f.name}"
            if hints[f.name] is float and key not in _EXCLUDED:
                keys.append(key)
    for i in range(len(scenario.disturbances)):
        keys += [f"disturbance[{i}].time_s", f"disturbance[{i}].torque_nm"]
    return keys


def _field_of(key: str) -> tuple[type, str]:
    match = EVENT_KEY.match(key)
    if match:
        return DisturbanceEvent, match.group(2)
    section, name = key.split(".", 1)
    return _SECTION_TYPES[section], name


def allowed_range(key: str) -> _Allowed:
    cls, name = _field_of(key)
    meta = {f.name: f.metadata for f in dataclasses.fields(cls)}[name]
    lo, hi, lo_open, hi_open = meta.get("range", (-math.inf, math.inf, False, False))
    return _Allowed(lo, hi, lo_open, hi_open)


def nominal_value(scenario: Scenario, key: str) -> float:
    match = EVENT_KEY.match(key)
    if match:
        return float(getattr(scenario.disturbances[int(match.group(1))], match.group(2)))
    section, name = key.split(".", 1)
    return float(getattr(getattr(scenario, section), name))


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _parse_parameter(
    key: str, table: Any, scenario: Scenario, method: str, source: str
) -> Parameter:
    where = f"vary.{key}"
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{where}] must be a table (dist = ..., relative = [...])")
    unknown = sorted(set(table) - set(_VARY_KEYS))
    if unknown:
        raise ConfigError(
            f"{source}: unknown key {where}.{unknown[0]} (allowed: {', '.join(_VARY_KEYS)})"
        )
    dist = table.get("dist")
    if dist not in DISTRIBUTIONS:
        raise ConfigError(
            f"must be one of {', '.join(DISTRIBUTIONS)}",
            key=f"{where}.dist",
            value=dist,
            source=source,
        )
    nominal = nominal_value(scenario, key)
    if dist == "normal":
        given = [k for k in ("relative_sd", "absolute_sd") if k in table]
        wrong = [k for k in ("relative", "absolute") if k in table]
    else:
        given = [k for k in ("relative", "absolute") if k in table]
        wrong = [k for k in ("relative_sd", "absolute_sd") if k in table]
    if wrong:
        raise ConfigError(f"{source}: {where}.{wrong[0]}: not a key of dist = {dist!r}")
    if len(given) != 1:
        options = " or ".join(
            ("relative_sd", "absolute_sd") if dist == "normal" else ("relative", "absolute")
        )
        raise ConfigError(f"{source}: {where}: give exactly one of {options}")
    form = given[0]
    relative = form.startswith("relative")
    value = table[form]
    if relative and nominal == 0.0:
        raise ConfigError(
            f"the nominal value is 0, so every multiple of it is 0: use "
            f"{'absolute_sd' if dist == 'normal' else 'absolute'}",
            key=f"{where}.{form}",
            value=value,
            source=source,
        )
    points = table.get("points", 0)
    if method == "grid":
        if dist == "normal":
            raise ConfigError(
                f"{source}: {where}.dist: a grid needs uniform or log_uniform, not normal"
            )
        if isinstance(points, bool) or not isinstance(points, int) or points < 1:
            raise ConfigError(
                "a grid needs a whole number of points >= 1",
                key=f"{where}.points",
                value=points,
                source=source,
            )
    elif "points" in table:
        raise ConfigError(f'{source}: {where}.points: only for method = "grid"')
    allowed = allowed_range(key)
    if dist == "normal":
        if not _number(value) or value < 0:
            raise ConfigError(
                "expected a standard deviation >= 0",
                key=f"{where}.{form}",
                value=value,
                source=source,
            )
        if not allowed.contains(nominal):
            raise ConfigError(
                f"{source}: {where}: the nominal value {nominal:g} is outside {allowed}"
            )
        return Parameter(key, dist, relative, sd=float(value), points=0)
    if not (isinstance(value, list) and len(value) == 2 and all(_number(v) for v in value)):
        raise ConfigError("expected [low, high]", key=f"{where}.{form}", value=value, source=source)
    low, high = float(value[0]), float(value[1])
    if high < low:
        raise ConfigError(
            "negative width (high < low)", key=f"{where}.{form}", value=value, source=source
        )
    param = Parameter(key, dist, relative, low=low, high=high, points=points)
    lo, hi = param.bounds(nominal)
    if dist == "log_uniform" and not (lo > 0.0 and hi > 0.0):
        raise ConfigError(
            "log_uniform needs values > 0", key=f"{where}.{form}", value=value, source=source
        )
    for end in (lo, hi):
        if not allowed.contains(end):
            raise ConfigError(
                f"gives {key} = {end:g}, outside its allowed {allowed}",
                key=f"{where}.{form}",
                value=value,
                source=source,
            )
        try:
            scenario.with_values({key: end}, source)
        except ConfigError as exc:
            raise ConfigError(
                f"gives {key} = {end:g}: {exc.reason}",
                key=f"{where}.{form}",
                value=value,
                source=source,
            ) from None
    return param


def parse_spec(text: str, source: str, scenario: Scenario) -> SweepSpec:
    """Validate a spec's TOML text against the scenario it will sweep.

    Raises :class:`~dadhil.errors.ConfigError` naming the spec, the key and
    what is allowed: an unknown parameter, a negative width, zero samples...
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: invalid TOML ({exc})") from None
    unknown = sorted(set(raw) - set(_TOP_KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown key {unknown[0]} (allowed: {', '.join(_TOP_KEYS)})")
    method = raw.get("method", "monte_carlo")
    if method not in METHODS:
        raise ConfigError(
            f"must be one of {', '.join(METHODS)}", key="method", value=method, source=source
        )
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("expected a non-negative integer", key="seed", value=seed, source=source)
    worst = raw.get("worst", 5)
    if isinstance(worst, bool) or not isinstance(worst, int) or worst < 0:
        raise ConfigError(
            "expected a non-negative integer", key="worst", value=worst, source=source
        )
    designs = raw.get("designs", ["scenario"])
    if (
        not isinstance(designs, list)
        or not designs
        or any(d not in DESIGNS for d in designs)
        or len(set(designs)) != len(designs)
    ):
        raise ConfigError(
            f"expected a list of distinct names from {', '.join(DESIGNS)}",
            key="designs",
            value=designs,
            source=source,
        )
    if "best" in designs and not scenario.best:
        raise ConfigError(
            f"the scenario {scenario.name} has no [best] table",
            key="designs",
            value=designs,
            source=source,
        )
    vary_raw = raw.get("vary", {})
    if not isinstance(vary_raw, dict) or not vary_raw:
        raise ConfigError(f'{source}: vary: expected at least one [vary."KEY"] table')
    allowed_keys = parameter_keys(scenario)
    params = []
    for key, table in vary_raw.items():
        if key not in allowed_keys:
            raise ConfigError(
                f"{source}: unknown parameter vary.{key} for scenario {scenario.name} "
                f"(allowed: {', '.join(allowed_keys)})"
            )
        params.append(_parse_parameter(key, table, scenario, method, source))
    if method == "grid":
        if "samples" in raw:
            raise ConfigError(
                f"{source}: samples: a grid has the product of its points, do not give it"
            )
        samples = math.prod(p.points for p in params)
        if samples > MAX_SAMPLES:
            raise ConfigError(f"{source}: the grid has {samples} points, more than {MAX_SAMPLES}")
    else:
        given = raw.get("samples")
        if isinstance(given, bool) or not isinstance(given, int) or not 1 <= given <= MAX_SAMPLES:
            raise ConfigError(
                f"expected a whole number in [1, {MAX_SAMPLES}]",
                key="samples",
                value=given,
                source=source,
            )
        samples = given
    return SweepSpec(source, method, samples, seed, tuple(designs), tuple(params), worst, text)


def load_spec(path: str | None, scenario: Scenario) -> SweepSpec:
    """The spec file at ``path``, or the packaged default study (``None``)."""
    if path is None:
        return parse_spec(DEFAULT_SPEC, "sweep:default", scenario)
    return parse_spec(read_text(Path(path), "sweep spec"), path, scenario)


def _sample_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence(seed, spawn_key=(index, 1)).generate_state(1)[0])


def draw_samples(spec: SweepSpec, scenario: Scenario) -> list[Sample]:
    """Every sample of the study, in index order (a function of spec and index only)."""
    nominal = [nominal_value(scenario, p.key) for p in spec.vary]
    if spec.method == "grid":
        axes = [p.grid(n) for p, n in zip(spec.vary, nominal, strict=True)]
        return [
            Sample(i, _sample_seed(spec.seed, i), tuple(values))
            for i, values in enumerate(itertools.product(*axes))
        ]
    allowed = [allowed_range(p.key) for p in spec.vary]
    out = []
    for i in range(spec.samples):
        rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(i, 0)))
        values = tuple(
            p.draw(rng, n, a) for p, n, a in zip(spec.vary, nominal, allowed, strict=True)
        )
        out.append(Sample(i, _sample_seed(spec.seed, i), values))
    return out


def truth_scenario(scenario: Scenario, spec: SweepSpec, sample: Sample) -> Scenario:
    """The truth plant of one sample: the scenario with the sample's values and seed."""
    source = f"{spec.source} sample {sample.index}"
    out = scenario.with_values(dict(zip(spec.keys, sample.values, strict=True)), source)
    # The controller stays designed for the nominal model: its values of the varied
    # keys go to [design] tables, so that the file of a run (dump_scenario) is
    # re-run by `dadhil sim` exactly, with the controller the sweep ran.
    model = scenario.for_design()
    design = {k: dict(v) for k, v in scenario.design.items()}
    for key in spec.keys:
        section, _, name = key.partition(".")
        if section in DESIGN_SECTIONS:
            design.setdefault(section, {})[name] = getattr(getattr(model, section), name)
    return dataclasses.replace(out, seed=sample.seed, design=design)


def design_scenario(scenario: Scenario, design: str) -> Scenario:
    """The nominal scenario with a design's controller: ``scenario``, ``best`` or ``pid``."""
    if design == "best":
        return scenario.with_controller(**scenario.best)
    if design == "pid":
        return scenario.with_controller(law="pid")
    return scenario


def percentiles(values: Sequence[float], qs: Sequence[float]) -> list[float]:
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if arr.size == 0:
        return [math.nan for _ in qs]
    return [float(v) for v in np.percentile(arr, qs)]

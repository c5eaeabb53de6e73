"""``dadhil report FILE.mcap --out DIR``: figures and a summary of one recorded controller run.

What it is for
    A run recorded with ``dadhil run/hil --record FILE.mcap`` holds each
    RUNNING cycle on ``/dadhil/controller``, the phase changes on
    ``/dadhil/events``, every raw frame on ``/can/<channel>/frames`` and the
    whole scenario as the attachment ``scenario.toml`` (channels: see
    :mod:`dadhil.node.recorder` and :mod:`dadhil.bus.mcaplog`). This module reads
    such a file back (:func:`read_recording`) and writes into ``DIR``
    (:func:`write_report`), one PNG per figure:

    ``angle.png``        the reading theta and the reference r;
    ``error.png``        e = theta - r with the 2 % settling band, the phase
                         changes and the scenario's load steps;
    ``disturbance.png``  the observer's estimate d (rad/s^2, lumped) turned into
                         a load-side torque and drawn against the true load step;
    ``torques.png``      tau1, tau2 and the dual drive's preload bias;
    ``latency.png``      histogram of latency_us with p50 and p99;
    ``bus_load.png``     bus load per :data:`BUS_WINDOW_S` window, % of the bit rate;

    and ``summary.md`` (``summary.json``, the same figures unrounded): the
    metrics of :func:`dadhil.control.metrics.scenario_metrics` over the cycles
    that had a reading (t = k T, theta from the reading) and the run's facts.

The disturbance figure
    The controller's d is an acceleration (docs/design.md §3.1: it enters
    theta'' directly) in which the ``paper`` model also lumps gravity. The
    figure shows J_e d - G sin(theta_hat) (``linearized``: J_e d - G (sin
    theta_hat - theta_hat)), J_e and G from
    :func:`dadhil.control.design.rigid_model`: what is left is the load torque,
    plus friction and model error, in N m on the load side.

Limits
    The bus load is the worst-case stuffed frame length
    (:func:`dadhil.bus.busload.frame_bits`) of the frames the controller
    recorded, at ``--bitrate`` (else the ``bitrate`` key of the ``dadhil``
    metadata record, else 1 Mbit/s): frames it filtered out are not counted.
    Times on the figures are the reference time k T; events and frames (wall
    clock) are placed on it by the median offset between the cycles' wall
    and reference times. A file without its footer is refused (``dadhil log
    recover`` makes it whole first).

Wiring: :func:`add_report_command` adds ``report`` to the ``dadhil`` sub-commands;
``python -m dadhil.app.logreport FILE --out DIR`` runs it alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from mcap.records import Attachment, Channel, Message, Metadata
from numpy.typing import NDArray

from dadhil.app.cmdline import command_main
from dadhil.app.logtool import log_info
from dadhil.app.report import (
    figure,
    fmt_metric,
    mark_load_steps,
    md_cell,
    save_figure,
    save_json,
    shade_band,
    write_text,
)
from dadhil.bus.busload import bus_load, message_bits
from dadhil.bus.mcaplog import McapReader, open_log, scan
from dadhil.bus.timing import percentile
from dadhil.config import Scenario, load_scenario
from dadhil.control.design import rigid_model
from dadhil.control.metrics import scenario_metrics
from dadhil.errors import ConfigError, DadhilError
from dadhil.node.recorder import CONTROLLER_TOPIC, EVENTS_TOPIC

if TYPE_CHECKING:
    from matplotlib.axes import Axes

FloatArray = NDArray[np.float64]

SCENARIO_ATTACHMENT = "scenario.toml"
METADATA_NAME = "dadhil"
DEFAULT_BITRATE = 1_000_000
BUS_WINDOW_S = 0.1
"""Width of one bus-load window, s."""
FIGURES = ("angle", "error", "disturbance", "torques", "latency", "bus_load")
"""The PNG files :func:`write_report` writes (``<name>.png``)."""

_FIELDS = ("k", "t", "theta", "r", "theta_hat", "omega_hat", "disturbance", "u", "tau1", "tau2")
_EVENT_COLOUR = "#0072B2"
_SAFE_COLOUR = "#D55E00"


class RecordingError(DadhilError, ValueError):
    """An MCAP file is not a controller recording this report can read (names file and reason)."""


@dataclass(frozen=True)
class PhaseEvent:
    t: float  # reference time (s) the change is placed at
    old: str
    new: str
    cause: str | None


@dataclass(frozen=True)
class BusTrace:
    """Bus load of one CAN channel: window start times (s, reference time) and load (fraction)."""

    topic: str
    frames: int
    t: FloatArray
    load: FloatArray


@dataclass(frozen=True)
class Recording:
    """What :func:`read_recording` found: the cycles as arrays (NaN theta: predicted cycle)."""

    path: str
    scenario: Scenario
    scenario_note: str | None  # where the scenario came from when not the attachment
    metadata: dict[str, str]
    k: NDArray[np.int64]
    t: FloatArray
    theta: FloatArray
    r: FloatArray
    theta_hat: FloatArray
    omega_hat: FloatArray
    disturbance: FloatArray
    u: FloatArray
    tau1: FloatArray
    tau2: FloatArray
    latency_us: FloatArray
    events: tuple[PhaseEvent, ...]
    bus: tuple[BusTrace, ...]
    bitrate: float

    @property
    def valid(self) -> NDArray[np.bool_]:
        """Cycles with an encoder reading (the others ran on the observer's prediction)."""
        return np.asarray(np.isfinite(self.theta))

    @property
    def end_s(self) -> float:
        """Reference time just after the last cycle."""
        return float(self.t[-1]) + self.scenario.period_s

    @property
    def safe_cause(self) -> str | None:
        for ev in self.events:
            if ev.new == "SAFE":
                return ev.cause or "(no cause recorded)"
        return None


# --------------------------------------------------------------------------- reading


def _scenario_from_text(text: str, where: str) -> Scenario:
    # config.py loads scenarios from paths only: the attachment goes through a file
    # of its own name, so a ConfigError reads "scenario.toml: ...", not a temp name.
    with tempfile.TemporaryDirectory(prefix="dadhil-report-") as tmp:
        path = Path(tmp) / SCENARIO_ATTACHMENT
        path.write_text(text, encoding="utf-8")
        try:
            scenario = load_scenario(str(path))
        except ConfigError as exc:
            raise RecordingError(
                f"{where}: its {SCENARIO_ATTACHMENT} attachment is not a valid scenario "
                f"({str(exc).replace(str(path), SCENARIO_ATTACHMENT)})"
            ) from None
    return dataclasses.replace(scenario, source=f"{where}:{SCENARIO_ATTACHMENT}")


def _number(value: Any) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{value!r} is not a number")
    return float(value)


def _column(name: str, cycles: Sequence[dict[str, Any]], key: str) -> FloatArray:
    """One field of every cycle as floats (NaN for null or absent)."""
    out = np.empty(len(cycles))
    for i, cycle in enumerate(cycles):
        try:
            out[i] = _number(cycle.get(key))
        except TypeError as exc:
            raise RecordingError(f"{name}: {CONTROLLER_TOPIC} record {i}: {key}: {exc}") from None
    return out


def _bitrate(metadata: dict[str, str], given: float | None, name: str) -> float:
    if given is not None:
        return float(given)
    text = metadata.get("bitrate")
    if text is None:
        return float(DEFAULT_BITRATE)
    try:
        rate = float(text)
    except ValueError:
        rate = -1.0
    if not 0 < rate < 1e9:
        raise RecordingError(f"{name}: metadata {METADATA_NAME}.bitrate = {text!r}: not a bit rate")
    return rate


def read_recording(path: str | os.PathLike[str], *, bitrate: float | None = None) -> Recording:
    """Read a controller run recorded by ``dadhil run/hil --record``.

    Raises:
        McapLogError: the file is missing, not a regular file, not MCAP, or cut
            short (no footer).
        RecordingError: it has no ``/dadhil/controller`` cycles (a bus-only
            recording), a record does not parse, or no scenario is known.
    """
    name = os.fspath(path)
    info = log_info(name)  # refuses garbage and cut files, with the recover hint
    counts = {c.topic: c.messages for c in info.channels}
    if CONTROLLER_TOPIC not in counts:
        raise RecordingError(
            f"{name}: a bus-only recording (no {CONTROLLER_TOPIC} channel: frames only, "
            "as python -m can.logger writes); record a controller run with "
            "`dadhil hil --record FILE.mcap` (or `dadhil run --record`), or see what this "
            f"file holds with `dadhil log info {name}`"
        )
    if counts[CONTROLLER_TOPIC] == 0:
        raise RecordingError(
            f"{name}: {CONTROLLER_TOPIC} holds no control cycle (the controller never ran)"
        )

    topics: dict[int, str] = {}
    cycles: list[dict[str, Any]] = []
    raw_events: list[tuple[int, dict[str, Any]]] = []
    cycle_ns: list[int] = []
    metadata: dict[str, str] = {}
    scenario_text: str | None = None
    with open_log(name) as f:
        for record in scan(f, name):
            if isinstance(record, Message):
                topic = topics.get(record.channel_id)
                if topic not in (CONTROLLER_TOPIC, EVENTS_TOPIC):
                    continue
                try:
                    obj = json.loads(record.data)
                except ValueError as exc:
                    raise RecordingError(f"{name}: {topic}: a record is not JSON ({exc})") from None
                if not isinstance(obj, dict):
                    raise RecordingError(f"{name}: {topic}: a record is not a JSON object")
                if topic == CONTROLLER_TOPIC:
                    cycles.append(obj)
                    cycle_ns.append(record.log_time)
                else:
                    raw_events.append((record.log_time, obj))
            elif isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                metadata = dict(record.metadata)
            elif isinstance(record, Attachment) and record.name == SCENARIO_ATTACHMENT:
                try:
                    scenario_text = bytes(record.data).decode("utf-8")
                except UnicodeDecodeError:
                    raise RecordingError(
                        f"{name}: its {SCENARIO_ATTACHMENT} attachment is not UTF-8 text"
                    ) from None

    note = None
    if scenario_text is not None:
        scenario = _scenario_from_text(scenario_text, name)
    elif "scenario" in metadata:
        try:
            scenario = load_scenario(metadata["scenario"])
        except ConfigError as exc:
            raise RecordingError(
                f"{name}: no {SCENARIO_ATTACHMENT} attachment, and its scenario "
                f"{metadata['scenario']!r} cannot be loaded here ({exc})"
            ) from None
        note = (
            f"no {SCENARIO_ATTACHMENT} in the recording: the scenario is today's "
            f"{scenario.source}, which may differ from the one that ran"
        )
    else:
        raise RecordingError(
            f"{name}: no {SCENARIO_ATTACHMENT} attachment and no scenario in its "
            f"{METADATA_NAME!r} metadata: the figures need the scenario"
        )

    arrays = {key: _column(name, cycles, key) for key in (*_FIELDS, "latency_us")}
    k = arrays["k"]
    if np.isnan(k).any():
        raise RecordingError(f"{name}: {CONTROLLER_TOPIC}: a record has no cycle index k")
    order = np.argsort(k, kind="stable")  # written in order; a merged file need not be
    arrays = {key: a[order] for key, a in arrays.items()}
    period = scenario.period_s
    t = arrays["k"] * period  # the reference time, as the loop's own metrics take it
    wall = np.asarray(cycle_ns, dtype=np.int64)[order]
    # Wall time minus reference time: the run's start on the wall clock (median: a
    # late cycle's log time is its own delay, not the clock's).
    offset_ns = int(np.median(wall - np.round(t * 1e9).astype(np.int64)))

    events = []
    for ns, obj in sorted(raw_events, key=lambda item: item[0]):
        old, new, cause = obj.get("old"), obj.get("new"), obj.get("cause")
        if not isinstance(old, str) or not isinstance(new, str):
            raise RecordingError(f"{name}: {EVENTS_TOPIC}: a record has no old and new phase")
        events.append(PhaseEvent((ns - offset_ns) / 1e9, old, new, cause if cause else None))

    rate = _bitrate(metadata, bitrate, name)
    return Recording(
        path=name,
        scenario=scenario,
        scenario_note=note,
        metadata=metadata,
        k=arrays["k"].astype(np.int64),
        t=t,
        theta=arrays["theta"],
        r=arrays["r"],
        theta_hat=arrays["theta_hat"],
        omega_hat=arrays["omega_hat"],
        disturbance=arrays["disturbance"],
        u=arrays["u"],
        tau1=arrays["tau1"],
        tau2=arrays["tau2"],
        latency_us=arrays["latency_us"],
        events=tuple(events),
        bus=_bus_traces(name, offset_ns, rate),
        bitrate=rate,
    )


def _bus_traces(name: str, offset_ns: int, bitrate: float) -> tuple[BusTrace, ...]:
    """Bus load per :data:`BUS_WINDOW_S` window of each channel's raw frames."""
    per_channel: dict[str, tuple[list[int], list[float]]] = {}
    with McapReader(name) as reader:
        for ns, msg in reader.frames():
            bits = message_bits(msg)
            times, busy = per_channel.setdefault(str(msg.channel), ([], []))
            times.append(ns)
            busy.append(bits.duration(bitrate))
    traces = []
    for channel, (times, busy) in sorted(per_channel.items()):
        ts = (np.asarray(times, dtype=np.int64) - offset_ns) / 1e9
        start = math.floor(float(ts.min()) / BUS_WINDOW_S)
        index = np.floor(ts / BUS_WINDOW_S).astype(np.int64) - start
        sums = np.bincount(index, weights=np.asarray(busy), minlength=int(index.max()) + 1)
        load = np.asarray([bus_load(s, BUS_WINDOW_S) for s in sums], dtype=float)
        t0 = np.asarray((start + np.arange(sums.size)) * BUS_WINDOW_S, dtype=np.float64)
        traces.append(BusTrace(channel, len(times), t0, load))
    return tuple(traces)


# --------------------------------------------------------------------------- figures


def run_metrics(rec: Recording) -> dict[str, Any]:
    """:func:`scenario_metrics` over the cycles with a reading; load steps after the end dropped."""
    v = rec.valid
    if not v.any():
        raise RecordingError(f"{rec.path}: no cycle has an encoder reading: no tracking metrics")
    return scenario_metrics(rec.scenario, rec.t[v], rec.theta[v] - rec.r[v], until_s=rec.end_s)


def load_torque_estimate(scenario: Scenario, theta_hat: FloatArray, d: FloatArray) -> FloatArray:
    """The load-side torque (N m) the observer's lumped d (rad/s^2) stands for (module doc)."""
    dual = scenario.controller.drive == "dual"
    rigid = rigid_model(scenario.plant, motors_engaged=2 if dual else 1)
    gravity = rigid.gravity * np.sin(theta_hat)
    if scenario.controller.model == "linearized":
        gravity = gravity - rigid.gravity * theta_hat  # the model's A holds the linear part
    return np.asarray(rigid.inertia * d - gravity, dtype=float)


def _mark_events(ax: Axes, events: Sequence[PhaseEvent], t_lo: float, t_hi: float) -> None:
    for ev in events:
        if not t_lo <= ev.t <= t_hi:
            continue
        colour = _SAFE_COLOUR if ev.new == "SAFE" else _EVENT_COLOUR
        ax.axvline(ev.t, color=colour, ls="-.", lw=1.0, zorder=1)
        label = f" {ev.old}→{ev.new}" + (f": {ev.cause}" if ev.cause else "")
        ax.annotate(
            label,
            xy=(ev.t, 0.0),
            xycoords=ax.get_xaxis_transform(),
            xytext=(2, 3),
            textcoords="offset points",
            fontsize=8,
            color=colour,
            rotation=90,
            va="bottom",
        )


def _finish(ax: Axes, title: str, xlabel: str = "t = k T [s]") -> None:
    ax.set_title(title, loc="left", fontsize=10)
    ax.set_xlabel(xlabel)
    ax.grid(True, lw=0.4, alpha=0.5)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def _heading(rec: Recording) -> str:
    return f"{Path(rec.path).name}, scenario {rec.scenario.name}"


def write_figures(rec: Recording, metrics: dict[str, Any], out: Path) -> list[Path]:
    """The PNGs of :data:`FIGURES` in ``out`` (an existing directory); their paths."""
    sc = rec.scenario
    v = rec.valid
    t_end = rec.end_s
    written: list[Path] = []

    def save(fig: Any, stem: str) -> None:
        fig.suptitle(_heading(rec), fontsize=11)
        path = out / f"{stem}.png"
        save_figure(fig, path)
        written.append(path)

    fig, (ax,) = figure(1, 4.0)
    ax.plot(rec.t, rec.r, color="black", ls="--", lw=1.0, label="reference r")
    ax.plot(rec.t[v], rec.theta[v], color="#0072B2", lw=1.2, label="reading θ")
    ax.set_ylabel("angle [rad]")
    mark_load_steps([ax], sc.disturbances, t_end)
    _finish(ax, "load angle θ (encoder reading) and reference r")
    save(fig, "angle")

    fig, (ax,) = figure(1, 4.5)
    e_mrad = (rec.theta[v] - rec.r[v]) * 1e3
    band = float(metrics.get("band_rad") or 0.0) * 1e3
    if band > 0:
        shade_band(ax, band, f"2 % settling band ±{band:g} mrad")
    ax.plot(rec.t[v], e_mrad, color="#0072B2", lw=0.9)
    ax.axhline(0.0, color="black", lw=0.5, zorder=0)
    ax.set_ylabel("e = θ − r [mrad]")
    mark_load_steps([ax], sc.disturbances, t_end)
    _mark_events(ax, rec.events, float(rec.t[0]) - 1.0, t_end + 1.0)
    settle = metrics.get("settling_time_s")
    if settle is not None:
        ax.axvline(float(rec.t[v][0]) + settle, color="black", ls=":", lw=1.0)
    _finish(
        ax,
        f"tracking error: RMSE {fmt_metric('rmse_rad', metrics.get('rmse_rad'))} rad, "
        f"settling {fmt_metric('settling_time_s', settle, metrics)}"
        + (" s" if settle is not None else "")
        + f", max |e| {fmt_metric('max_abs_error_rad', metrics.get('max_abs_error_rad'))} rad",
    )
    save(fig, "error")

    fig, (ax,) = figure(1, 4.0)
    ctrl = sc.controller
    if ctrl.law == "regulator" and ctrl.observer != "none":
        est = load_torque_estimate(sc, rec.theta_hat, rec.disturbance)
        ax.plot(rec.t, est, color="#CC79A7", lw=0.9, label="from the observer's d")
        title = "load torque: the observer's estimate (J_e d minus gravity) and the true step"
    else:
        title = "load torque: no estimate (this design has no disturbance observer)"
    true_load = np.asarray([sc.load_torque_nm(float(tk)) for tk in rec.t])
    ax.plot(rec.t, true_load, color="black", ls="--", lw=1.2, label="true load (scenario)")
    ax.set_ylabel("load torque, load side [N m]")
    mark_load_steps([ax], sc.disturbances, t_end)
    _finish(ax, title)
    save(fig, "disturbance")

    fig, (ax,) = figure(1, 4.0)
    ax.plot(rec.t, rec.tau1, color="#E69F00", lw=0.9, label="τ1 (drive 1)")
    ax.plot(rec.t, rec.tau2, color="#009E73", lw=0.9, alpha=0.9, label="τ2 (drive 2)")
    if ctrl.drive == "dual":
        # The bias is the floor each drive pushes with; a drive convention with opposed
        # signs puts one of them at -bias, so that line is drawn only when it is used.
        signs = [1.0] + ([-1.0] if min(rec.tau1.min(), rec.tau2.min()) < 0 else [])
        for i, sign in enumerate(signs):
            label = f"preload bias {ctrl.bias_nm:g} N m" if i == 0 else None
            ax.axhline(sign * ctrl.bias_nm, color="grey", ls=":", lw=1.2, label=label)
    ax.set_ylabel("torque command, motor side [N m]")
    mark_load_steps([ax], sc.disturbances, t_end)
    _finish(ax, f"drive torque commands ({ctrl.drive} drive)")
    save(fig, "torques")

    fig, (ax,) = figure(1, 4.0)
    lat = rec.latency_us[np.isfinite(rec.latency_us)]
    if lat.size:
        ax.hist(lat, bins=min(100, max(10, lat.size // 20)), color="#56B4E9")
        for q, ls in ((50, "--"), (99, ":")):
            value = percentile(lat, q)
            if value is not None:
                ax.axvline(value, color="black", ls=ls, lw=1.0, label=f"p{q} {value:.1f} µs")
        ax.set_yscale("log")
    ax.set_ylabel("cycles")
    title = f"cycle latency, encoder frame read to both commands sent ({lat.size} cycles)"
    _finish(ax, title, "latency [µs]")
    save(fig, "latency")

    fig, (ax,) = figure(1, 4.0)
    for trace in rec.bus:
        edges = np.append(trace.t, trace.t[-1] + BUS_WINDOW_S)  # the last window drawn whole
        load = np.append(trace.load, trace.load[-1]) * 100
        ax.step(edges, load, where="post", lw=1.0, label=f"channel {trace.topic}")
    ax.set_ylabel(f"bus load [% of {rec.bitrate / 1e6:g} Mbit/s]")
    ax.set_ylim(bottom=0)
    _finish(
        ax,
        f"bus load per {BUS_WINDOW_S * 1e3:g} ms, worst-case stuffed frames the controller saw"
        if rec.bus
        else "bus load: no raw frames in the recording",
    )
    save(fig, "bus_load")
    return written


# --------------------------------------------------------------------------- summary


def summary_facts(rec: Recording, metrics: dict[str, Any]) -> dict[str, Any]:
    """The run's facts and metrics, JSON-ready (``summary.json``)."""
    peak = max((float(tr.load.max()) for tr in rec.bus if tr.load.size), default=None)
    return {
        "file": rec.path,
        "scenario": rec.scenario.name,
        "scenario_note": rec.scenario_note,
        "metadata": rec.metadata,
        "cycles": int(rec.t.size),
        "predicted_cycles": int(np.sum(~rec.valid)),
        "duration_s": rec.end_s - float(rec.t[0]),
        "phase_changes": [dataclasses.asdict(ev) for ev in rec.events],
        "safe_cause": rec.safe_cause,
        "latency_p50_us": percentile(rec.latency_us[np.isfinite(rec.latency_us)], 50),
        "latency_p99_us": percentile(rec.latency_us[np.isfinite(rec.latency_us)], 99),
        "bitrate": rec.bitrate,
        "peak_bus_load": peak,
        "frames": {tr.topic: tr.frames for tr in rec.bus},
        "metrics": metrics,
    }


def summary_markdown(facts: dict[str, Any]) -> str:
    m = facts["metrics"]

    def us(value: float | None) -> str:
        return "-" if value is None else f"{value:.1f} µs"

    peak = facts["peak_bus_load"]
    rows = [
        ("scenario", f"`{facts['scenario']}`"),
        ("duration", f"{facts['duration_s']:.3f} s"),
        ("cycles", f"{facts['cycles']:,} ({facts['predicted_cycles']:,} without a reading)"),
        ("ended in SAFE", facts["safe_cause"] or "no"),
        ("latency p50 / p99", f"{us(facts['latency_p50_us'])} / {us(facts['latency_p99_us'])}"),
        (
            "peak bus load",
            "-"
            if peak is None
            else f"{peak * 100:.1f} % of {facts['bitrate'] / 1e6:g} Mbit/s "
            f"(per {BUS_WINDOW_S * 1e3:g} ms)",
        ),
    ]
    for key, value in facts["metadata"].items():
        if key != "scenario":
            rows.append((f"`{key}`", str(value)))
    lines = [f"# Run report: `{Path(facts['file']).name}`", ""]
    if facts["scenario_note"]:
        lines += [f"Note: {facts['scenario_note']}.", ""]
    lines += ["| fact | value |", "| --- | --- |"]
    lines += [f"| {md_cell(k)} | {md_cell(v)} |" for k, v in rows]
    lines += [
        "",
        "## Tracking (dadhil.control.metrics, cycles with a reading, t = k T)",
        "",
        "| metric | value |",
        "| --- | ---: |",
    ]
    for key, title in (
        ("rmse_rad", "RMSE [rad]"),
        ("rmse_steady_rad", "RMSE 2nd half [rad]"),
        ("settling_time_s", "settling [s]"),
        ("recovery_time_s", "recovery [s]"),
        ("max_abs_error_rad", "max |e| [rad]"),
        ("band_rad", "settling band [rad]"),
        ("load_steps", "load steps in the run"),
    ):
        cell = fmt_metric(key, m.get(key), m) if key != "band_rad" else f"{m[key]:.6f}"
        lines.append(f"| {md_cell(title)} | {cell} |")
    if facts["phase_changes"]:
        lines += ["", "## Phase changes", "", "| t [s] | from | to | cause |"]
        lines.append("| ---: | --- | --- | --- |")
        for ev in facts["phase_changes"]:
            cause = md_cell(ev["cause"] or "")
            lines.append(f"| {round(ev['t'], 3) + 0.0:.3f} | {ev['old']} | {ev['new']} | {cause} |")
    lines += ["", "Figures: " + ", ".join(f"`{name}.png`" for name in FIGURES) + ".", ""]
    return "\n".join(lines)


def write_report(rec: Recording, out: Path) -> list[Path]:
    """Figures, ``summary.md`` and ``summary.json`` in ``out`` (created if missing)."""
    if out.exists() and not out.is_dir():
        raise DadhilError(f"{out}: cannot write the report: not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DadhilError(
            f"{out}: cannot create the output directory ({exc.strerror or exc})"
        ) from None
    metrics = run_metrics(rec)
    written = write_figures(rec, metrics, out)
    facts = summary_facts(rec, metrics)
    write_text(out / "summary.md", summary_markdown(facts), "Markdown summary")
    save_json(out / "summary.json", facts)
    return [*written, out / "summary.md", out / "summary.json"]


# --------------------------------------------------------------------------- command line


def cmd_report(args: argparse.Namespace) -> int:
    rec = read_recording(args.file, bitrate=args.bitrate)
    written = write_report(rec, Path(args.out))
    if not args.quiet:
        m = run_metrics(rec)
        safe = f", ended in SAFE: {rec.safe_cause}" if rec.safe_cause else ""
        print(
            f"{rec.path}: scenario {rec.scenario.name}, {rec.t.size:,} cycles, "
            f"RMSE {fmt_metric('rmse_rad', m['rmse_rad'])} rad{safe}"
        )
        for path in written:
            print(f"  wrote {path}")
    return 0


def _positive_bitrate(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 < value < 1e9:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a bit rate in bit/s, e.g. 500000")
    return value


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE.mcap", help="a recording of dadhil run/hil --record")
    p.add_argument("--out", required=True, metavar="DIR", help="directory to write (created)")
    p.add_argument(
        "--bitrate", type=_positive_bitrate, help=f"bus bit rate, bit/s (default: the "
        f"recording's, else {DEFAULT_BITRATE:,})",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_report)


_DESCRIPTION = (
    "Figures (angle, tracking error with the settling band and events, load-torque "
    "estimate, drive torques, latency histogram, bus load) and summary.md of a "
    "controller run recorded with --record FILE.mcap."
)


def add_report_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``report`` to the ``dadhil`` sub-commands."""
    p = subparsers.add_parser(
        "report", help="figures and a summary of a recorded run", description=_DESCRIPTION
    )
    _add_arguments(p)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dadhil.app.logreport ...``: ``dadhil report ...``, as the CLI runs it."""
    return command_main("report", add_report_command, argv)


if __name__ == "__main__":
    sys.exit(main())

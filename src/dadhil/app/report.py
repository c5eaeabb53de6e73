"""Tables, plots and the ablation study: what ``dadhil sim`` and ``dadhil compare`` show.

Imperative shell around :mod:`dadhil.app.sim` and :mod:`dadhil.control.metrics`: it runs
simulations, formats their metrics and writes files. Plots are drawn on a bare
matplotlib ``Figure`` (the Agg canvas, no pyplot), so no display is needed and a
caller's own pyplot backend is left alone.

Every file is written through a temporary file beside it and renamed into place, so
a failed write leaves neither a half file nor the temporary one. A path given for a
file must name a file in an existing directory: a missing directory is reported,
never created (``run_compare``'s output directory is one the user asked for, and
is created). :func:`check_output_file` is that check, for callers that want to
refuse a bad path before a long run rather than after it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dadhil.app.sim import SimResult, simulate
from dadhil.config import ControllerConfig, DisturbanceEvent, Scenario
from dadhil.errors import DadhilError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

PAPER_RMSE = 0.18
PAPER_SETTLING_S = 2.4

METRIC_COLUMNS = (
    ("rmse_rad", "RMSE [rad]", "{:.5f}"),
    ("rmse_steady_rad", "RMSE 2nd half [rad]", "{:.6f}"),
    ("settling_time_s", "settling [s]", "{:.3f}"),
    ("recovery_time_s", "recovery [s]", "{:.3f}"),
    ("max_abs_error_rad", "max |e| [rad]", "{:.4f}"),
    ("gap_crossings", "gap crossings", "{:d}"),
)
"""(metrics key, column title, format): plain text, shared by the terminal table and
:func:`compare_markdown` (which escapes it with :func:`md_cell`)."""

PLOT_SUFFIXES = (".png", ".svg", ".pdf")
"""File types :func:`plot_run` and :func:`plot_compare` write, chosen by the suffix."""

ENVELOPE_WINDOW_S = 0.02
"""Window of the running maximum of |e| that ``compare.png`` draws on its log axis."""

# Okabe-Ito: distinct for the common colour-vision deficiencies and in greyscale print.
_COLOURS = ("#E69F00", "#D55E00", "#000000", "#0072B2", "#CC79A7", "#009E73", "#56B4E9")
_BAND_COLOUR = "#7f7f7f"
_EVENT_COLOUR = "#8b0000"


def fmt_metric(key: str, value: Any, metrics: dict[str, Any] | None = None) -> str:
    """One table cell; ``metrics`` (the whole row) tells "never" from "no load step"."""
    for k, _, pattern in METRIC_COLUMNS:
        if k == key:
            if value is None:
                if (
                    key == "recovery_time_s"
                    and metrics is not None
                    and not metrics.get("load_steps")
                ):
                    return "-"
                return "never" if key in ("settling_time_s", "recovery_time_s") else "-"
            return pattern.format(value)
    return str(value)


def md_cell(text: str) -> str:
    """``text`` as one GitHub-flavoured Markdown table cell: a bare ``|`` would split it."""
    return text.replace("\\", "\\\\").replace("|", "\\|")


@dataclass(frozen=True)
class Variant:
    key: str
    label: str
    changes: dict[str, Any]


def ablation_variants(scenario: Scenario) -> list[Variant]:
    """The compared designs; all but the best share the scenario's own gains."""
    variants = [
        Variant(
            "single_none", "single motor, no observer", {"drive": "single", "observer": "none"}
        ),
        Variant(
            "single_observer",
            "single motor, observer",
            {"drive": "single", "observer": "luenberger"},
        ),
        Variant("dual_none", "dual drive, no observer", {"drive": "dual", "observer": "none"}),
        Variant(
            "dual_observer",
            "dual drive, observer (the paper's method)",
            {"drive": "dual", "observer": "luenberger"},
        ),
        Variant("dual_pid", "dual drive, PID (same bandwidth)", {"drive": "dual", "law": "pid"}),
    ]
    if scenario.best:
        variants.append(
            Variant("best", "dual drive, best design", {"drive": "dual", **scenario.best})
        )
    return variants


# ------------------------------------------------------------------ writing files


def check_output_file(path: Path, what: str, suffixes: Collection[str] = ()) -> None:
    """Refuse ``path`` as a file to write (``what`` names it: "JSON", "plot").

    Raises :class:`~dadhil.errors.DadhilError`, one line naming the path, when it is a
    directory, when its directory does not exist (it is not created) or, with
    ``suffixes`` (lower case, with the dot), when its suffix is not one of them.
    """
    if path.is_dir():
        raise DadhilError(f"{path}: cannot write {what}: it is a directory")
    parent = path.parent
    if not parent.is_dir():
        reason = "is not a directory" if parent.exists() else "does not exist"
        raise DadhilError(f"{path}: cannot write {what}: directory {parent} {reason}")
    if suffixes and path.suffix.lower() not in suffixes:
        raise DadhilError(
            f"{path}: cannot write {what}: the name must end in {_one_of(sorted(suffixes))}"
        )


def _one_of(words: Sequence[str]) -> str:
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"


def _write_replacing(path: Path, what: str, write: Callable[[Path], object]) -> None:
    """``write`` a temporary file beside ``path``, then rename it over ``path``.

    On any failure (``KeyboardInterrupt`` included) the temporary file is removed;
    an ``OSError`` becomes one :class:`~dadhil.errors.DadhilError` line naming
    ``path`` (not the temporary name).
    """
    check_output_file(path, what)
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise DadhilError(f"{path}: cannot write {what} ({exc.strerror or exc})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str, what: str) -> None:
    """Write ``text`` (UTF-8) to ``path``, replacing it whole or not at all."""
    _write_replacing(path, what, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def save_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON to ``path``, replacing it whole or not at all.

    The payload is serialised first, so one that is not JSON-ready fails (``TypeError``,
    ``ValueError``) before anything is written.
    """
    text = json.dumps(payload, indent=2, sort_keys=False) + "\n"
    write_text(path, text, "JSON")


def save_figure(fig: Figure, path: Path) -> None:
    """Save ``fig`` in the format its suffix names (checked by the plot functions first)."""
    fmt = path.suffix.lower().lstrip(".")
    _write_replacing(path, "plot", lambda tmp: fig.savefig(tmp, format=fmt, dpi=110))


# ------------------------------------------------------------------ plots


def figure(rows: int, height: float) -> tuple[Figure, list[Axes]]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, height), layout="constrained")
    axes = fig.subplots(rows, 1, squeeze=False)[:, 0]
    return fig, list(axes)


def _design_label(c: ControllerConfig) -> str:
    if c.law == "pid":
        return f"{c.drive} drive, PID"
    observer = "no observer" if c.observer == "none" else f"{c.observer.capitalize()} observer"
    return f"{c.drive} drive, regulator, {observer}"


def mark_load_steps(
    axes: Sequence[Axes], disturbances: Sequence[DisturbanceEvent], t_end: float
) -> None:
    """A vertical line and its torque at every load step inside the run, on every panel."""
    for ev in disturbances:
        if ev.time_s > t_end:
            continue
        for ax in axes:
            ax.axvline(ev.time_s, color=_EVENT_COLOUR, ls="--", lw=1.0, zorder=1)
            ax.annotate(
                f" load step {ev.torque_nm:+g} N m",
                xy=(ev.time_s, 1.0),
                xycoords=ax.get_xaxis_transform(),
                xytext=(2, -2),
                textcoords="offset points",
                ha="left",
                va="top",
                fontsize=8,
                color=_EVENT_COLOUR,
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
                zorder=5,
            )


def shade_band(ax: Axes, band: float, label: str | None = None) -> None:
    ax.axhspan(-band, band, color=_BAND_COLOUR, alpha=0.15, lw=0, zorder=0, label=label)
    for y in (-band, band):
        ax.axhline(y, color=_BAND_COLOUR, ls=":", lw=0.9, zorder=0)


def _metric_text(key: str, metrics: dict[str, Any], unit: str) -> str:
    """A metric as a phrase: "0.134 s", or "never" / "-" without the unit."""
    value = metrics.get(key)
    if key == "recovery_time_s" and value == 0.0:
        return "0 s (e stayed in the band)"
    text = fmt_metric(key, value, metrics)
    return f"{text} {unit}" if value is not None else text


def _legend_above(ax: Axes) -> None:
    """The legend in the title row, right-aligned, where no data is."""
    ax.legend(
        loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=3, fontsize=8, frameon=False,
        borderaxespad=0.1,
    )  # fmt: skip


def plot_run(result: SimResult, path: Path) -> None:
    """One run at a glance, in five panels sharing the time axis.

    Angle and reference; the tracking error over its whole range; a zoom on the 2 %
    settling band with the settling time; the two drive commands; the observer's
    disturbance estimate. Every load step is a labelled vertical line on every panel.
    ``path`` must end in one of :data:`PLOT_SUFFIXES` and be in an existing directory.
    """
    check_output_file(path, "plot", PLOT_SUFFIXES)
    sc = result.scenario
    m = result.metrics
    t = result.t
    e_mrad = result.error * 1e3
    band = float(m.get("band_rad") or 0.0) * 1e3
    fig, axes = figure(5, 13.0)
    for ax in axes[1:]:
        ax.sharex(axes[0])

    ax = axes[0]
    ax.plot(t, result.reference, color="black", ls="--", lw=1.0, label="reference r")
    ax.plot(t, result.theta, color=_COLOURS[3], lw=1.3, alpha=0.9, label="load angle θ")
    ax.set_ylabel("angle [rad]")
    ax.set_title("load angle θ and reference r", loc="left", fontsize=10)
    _legend_above(ax)

    ax = axes[1]
    if band > 0:
        shade_band(ax, band, f"2 % settling band, ±{band:g} mrad")
    ax.plot(t, e_mrad, color=_COLOURS[3], lw=1.0)
    ax.axhline(0.0, color="black", lw=0.5, zorder=0)
    lo, hi = min(float(e_mrad.min()), -band), max(float(e_mrad.max()), band)
    pad = 0.06 * max(hi - lo, 1e-3)
    ax.set_ylim(lo - pad, hi + pad)
    ax.set_ylabel("e [mrad]")
    peak = float(np.max(np.abs(e_mrad)))
    ax.set_title(
        f"tracking error e = θ − r, full range (max |e| {peak:.3g} mrad)", loc="left", fontsize=10
    )
    _legend_above(ax)

    ax = axes[2]
    if band > 0:
        zoom = 1.5 * band
        shade_band(ax, band)
        what = f"the ±{band:g} mrad settling band"
    else:  # no band (a constant reference that starts on target): zoom on the second half
        zoom = 1.2 * max(float(np.max(np.abs(e_mrad[t >= t[-1] / 2]))), 1e-3)
        what = "the second half"
    ax.plot(t, e_mrad, color=_COLOURS[3], lw=1.0)
    ax.axhline(0.0, color="black", lw=0.5, zorder=0)
    ax.set_ylim(-zoom, zoom)
    ax.set_ylabel("e [mrad] (zoom)")
    settle = m.get("settling_time_s")
    ax.set_title(
        f"zoom on {what}: settling {_metric_text('settling_time_s', m, 's')}"
        + (" (clipped: see the full-range panel)" if peak > zoom else ""),
        loc="left",
        fontsize=10,
    )
    if settle is not None and band > 0:
        ax.axvline(settle, color="black", ls=":", lw=1.0)
        ax.annotate(
            f" settled {settle:.3f} s",
            xy=(settle, 0.0),
            xycoords=ax.get_xaxis_transform(),
            xytext=(2, 3),
            textcoords="offset points",
            fontsize=8,
        )

    ax = axes[3]
    ax.plot(t, result.tau1, color=_COLOURS[0], lw=0.9, label="motor 1 (τ1)")
    ax.plot(t, result.tau2, color=_COLOURS[5], lw=0.9, alpha=0.9, label="motor 2 (τ2)")
    ax.set_ylabel("command [N m]")
    ax.set_title("drive torque commands (motor side)", loc="left", fontsize=10)
    _legend_above(ax)

    ax = axes[4]
    c = sc.controller
    has_observer = c.law == "regulator" and c.observer != "none"
    ax.plot(t, result.disturbance, color=_COLOURS[4], lw=0.9)
    ax.set_ylabel("d estimate [rad/s²]")
    ax.set_title(
        "observer's estimate of the lumped disturbance d"
        if has_observer
        else "disturbance estimate: none (this design has no observer)",
        loc="left",
        fontsize=10,
    )
    ax.set_xlabel("t [s]")
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    for ax in axes:
        ax.grid(True, lw=0.4, alpha=0.5)
    axes[0].set_xlim(float(t[0]), max(sc.duration_s, float(t[-1])))
    mark_load_steps(axes, sc.disturbances, float(t[-1]))
    fig.suptitle(
        f"dadhil sim, scenario {sc.name}: {_design_label(sc.controller)}\n"
        f"RMSE {_metric_text('rmse_rad', m, 'rad')}, "
        f"settling {_metric_text('settling_time_s', m, 's')}"
        + (
            f", recovery after the load step {_metric_text('recovery_time_s', m, 's')}"
            if m.get("load_steps")
            else ""
        ),
        fontsize=11,
    )
    save_figure(fig, path)


def _envelope(abs_e: np.ndarray, window: int) -> np.ndarray:
    """Running maximum over ``window`` samples, centred (zero crossings of e dropped)."""
    from scipy.ndimage import maximum_filter1d

    return np.asarray(maximum_filter1d(abs_e, size=max(1, window), mode="nearest"))


def _linestyle(res: SimResult) -> str | tuple[float, tuple[float, ...]]:
    c = res.scenario.controller
    if c.law == "pid":
        return "-."
    if c.observer == "none":
        return (0, (5, 2)) if c.drive == "dual" else (0, (2, 1.5))
    return "-"


def plot_compare(results: dict[str, tuple[Variant, SimResult]], path: Path) -> None:
    """|e(t)| of every variant on a log axis, and a linear zoom on the second half.

    The top panel draws the running maximum of |e| over :data:`ENVELOPE_WINDOW_S`: on
    a log axis every zero crossing of e would otherwise be a spike to nothing and the
    traces a lawn. Traces are drawn worst first, so the best (lowest) lie on top; the
    designs without an observer are dashed, the PID dash-dotted. The zoom's limits
    follow the designs that settle; the others leave it, and the title says so.
    ``path`` must end in one of :data:`PLOT_SUFFIXES` and be in an existing directory.
    """
    check_output_file(path, "plot", PLOT_SUFFIXES)
    if not results:
        raise DadhilError("plot_compare: no results to plot")
    runs = list(results.values())
    scenario = runs[0][1].scenario
    band = float(runs[0][1].metrics.get("band_rad") or 0.0)
    band_label = f"2 % settling band ({band * 1e3:g} mrad)"
    styles: dict[str, dict[str, Any]] = {
        v.key: {
            "color": _COLOURS[i % len(_COLOURS)],
            "ls": _linestyle(r),
            "lw": 1.6 if r.scenario.controller.observer == "none" else 1.3,
        }
        for i, (v, r) in enumerate(runs)
    }
    # Worst steady state first: the smallest errors end on top, where nothing covers them.
    order = sorted(runs, key=lambda vr: -float(vr[1].metrics.get("rmse_steady_rad") or 0.0))

    fig, (top, zoom) = figure(2, 9.5)
    lows, highs = [], []
    for z, (v, r) in enumerate(order):
        window = round(ENVELOPE_WINDOW_S / r.scenario.period_s)
        env = _envelope(np.abs(r.error), window)
        positive = env[env > 0]
        if positive.size:
            lows.append(float(positive.min()))
            highs.append(float(positive.max()))
        top.plot(
            r.t, np.maximum(env, 1e-12), alpha=0.9, zorder=2 + z, label=v.label, **styles[v.key]
        )
    lo = min(lows + ([band] if band > 0 else [])) if lows else 1e-6
    hi = max(highs + ([band] if band > 0 else [])) if highs else 1.0
    top.set_yscale("log")
    top.set_ylim(lo / 1.6, hi * 1.6)
    if band > 0:
        top.axhline(band, color="black", ls=":", lw=1.0, zorder=1, label=band_label)
    top.set_ylabel(f"|e| [rad], running max over {ENVELOPE_WINDOW_S * 1e3:g} ms")
    top.set_title(
        f"scenario {scenario.name}: tracking error |e| = |θ − r| of each design, whole run "
        "(log scale)",
        loc="left",
        fontsize=10,
    )

    t_end = float(runs[0][1].t[-1])
    half_t = t_end / 2
    peaks: dict[str, float] = {}
    for z, (v, r) in enumerate(order):
        half = r.t >= half_t
        e_half = r.error[half] * 1e3
        peaks[v.key] = float(np.max(np.abs(e_half))) if e_half.size else 0.0
        zoom.plot(r.t[half], e_half, alpha=0.9, zorder=2 + z, **styles[v.key])
    steady = {v.key: float(r.metrics.get("rmse_steady_rad") or 0.0) for v, r in runs}
    settled = [peaks[k] for k, s in steady.items() if band <= 0 or s < band] or list(peaks.values())
    lim = max(1.15 * max(settled), 0.05)
    zoom.set_ylim(-lim, lim)
    zoom.set_xlim(half_t - 0.01 * t_end, max(scenario.duration_s, t_end))
    zoom.axhline(0.0, color="black", lw=0.5, zorder=0)
    if 0 < band * 1e3 < lim:
        shade_band(zoom, band * 1e3)
    off = [v.label for v, _ in runs if peaks[v.key] > lim]
    if band * 1e3 >= lim:
        note = f"the {band * 1e3:g} mrad band is beyond these axes"
    else:
        note = "grey: the settling band"
    zoom.set_ylabel("e [mrad] (zoom)")
    zoom.set_xlabel("t [s]")
    zoom.set_title(
        f"second half, zoom to ±{lim:.2g} mrad: steady state, backlash and load-step response"
        f" ({note})" + (f"\noff scale (see above): {'; '.join(off)}" if off else ""),
        loc="left",
        fontsize=10,
    )
    for ax in (top, zoom):
        ax.grid(True, which="major", lw=0.4, alpha=0.5)
    top.set_xlim(float(runs[0][1].t[0]), max(scenario.duration_s, t_end))
    mark_load_steps([top], scenario.disturbances, t_end)
    mark_load_steps([zoom], scenario.disturbances, t_end)
    handles, labels = top.get_legend_handles_labels()
    by_label = dict(zip(labels, handles, strict=True))
    keep = [v.label for v, _ in runs] + ([band_label] if band > 0 else [])
    fig.legend(
        [by_label[k] for k in keep],
        keep,
        loc="outside lower center",
        ncols=2,
        fontsize=9,
        frameon=False,
    )
    save_figure(fig, path)


# ------------------------------------------------------------------ the ablation study


def compare_markdown(scenario: Scenario, results: dict[str, tuple[Variant, SimResult]]) -> str:
    """``compare.md``: the scenario, one GitHub-flavoured table row per design, notes."""
    ref = scenario.reference
    events = ", ".join(f"{e.torque_nm:g} N m at {e.time_s:g} s" for e in scenario.disturbances)

    def row(first: str, cells: Sequence[str]) -> str:
        return "| " + " | ".join(md_cell(c) for c in (first, *cells)) + " |"

    paper = {"rmse_rad": f"{PAPER_RMSE:g}", "settling_time_s": f"{PAPER_SETTLING_S:g}"}
    lines = [
        f"# Ablation on scenario `{scenario.name}`",
        "",
        f"{scenario.description}. Reference: {ref.kind}, amplitude {ref.amplitude_rad:g} rad"
        + (f", {ref.frequency_hz:g} Hz" if ref.kind == "sine" else "")
        + f"; load steps: {events or 'none'}; {scenario.duration_s:g} s at "
        f"{scenario.loop.rate_hz:g} Hz with a {scenario.loop.command_delay_s * 1e3:g} ms "
        f"command delay, truth plant at {1 / scenario.plant.step_s:g} Hz. "
        "Errors are e = theta - r in rad; the settling band is 2 % of the reference amplitude.",
        "",
        row("design", [title for _, title, _ in METRIC_COLUMNS]),
        "| --- | " + " | ".join("---:" for _ in METRIC_COLUMNS) + " |",
    ]
    for variant, res in results.values():
        cells = [fmt_metric(k, res.metrics.get(k), res.metrics) for k, _, _ in METRIC_COLUMNS]
        lines.append(row(variant.label, cells))
    lines.append(
        row(
            "the paper's own figures (no reference, no units given)",
            [paper.get(k, "-") for k, _, _ in METRIC_COLUMNS],
        )
    )
    ctrl = scenario.controller
    lines += [
        "",
        "Notes:",
        "",
        f"- All but the best design share the scenario's gains: regulator poles "
        f"{list(ctrl.regulator_poles)} rad/s, delay pole {ctrl.delay_pole:g} rad/s, observer "
        f"poles {list(ctrl.observer_poles)} rad/s (the estimator without disturbance states "
        f"uses the first two), model `{ctrl.model}`, bias {ctrl.bias_nm:g} N m. "
        "Single-motor runs use the same gains, designed for one engaged rotor.",
        "- The PID is tuned by pole placement on the rigid-body model: all three closed-loop "
        "poles at minus the regulator's slowest pole magnitude, derivative filtered at "
        f"{ctrl.pid_derivative_filter_rad_s:g} rad/s, conditional-integration anti-windup.",
    ]
    if scenario.best:
        changes = ", ".join(f"{k} = {v}" for k, v in scenario.best.items())
        lines.append(f"- Best design: the scenario's `[best]` overrides ({changes}).")
    lines += [
        "- The paper reports RMSE 0.18 and settling 2.4 s but gives no reference signal, "
        "no units and no parameters, so its figures cannot be reproduced exactly; they are "
        "listed for scale only.",
        "- Gap crossings count every time a mesh enters its backlash gap after the start "
        "(both meshes; in single-motor runs the idle motor 2 is still geared to the load).",
        "",
    ]
    return "\n".join(lines)


def run_compare(
    scenario: Scenario,
    out_dir: Path,
    progress: Callable[[str, float], None] | None = None,
) -> dict[str, tuple[Variant, SimResult]]:
    """Run every variant, write compare.md, compare.json and compare.png into ``out_dir``.

    ``out_dir`` is created (with its parents) if missing; it is refused before any run
    when it exists and is not a directory.
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise DadhilError(f"{out_dir}: cannot write the comparison: not a directory")
    results: dict[str, tuple[Variant, SimResult]] = {}
    for variant in ablation_variants(scenario):
        sc = scenario.with_controller(**variant.changes)
        cb = None if progress is None else (lambda f, v=variant: progress(v.label, f))
        results[variant.key] = (variant, simulate(sc, progress=cb))
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DadhilError(
            f"{out_dir}: cannot create the output directory ({exc.strerror or exc})"
        ) from None
    write_text(out_dir / "compare.md", compare_markdown(scenario, results), "Markdown table")
    payload = {
        "scenario": scenario.name,
        "paper": {"rmse": PAPER_RMSE, "settling_time_s": PAPER_SETTLING_S},
        "variants": {
            key: {"label": v.label, "changes": v.changes, **r.summary()}
            for key, (v, r) in results.items()
        },
    }
    save_json(out_dir / "compare.json", payload)
    plot_compare(results, out_dir / "compare.png")
    return results

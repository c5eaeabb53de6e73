"""Tables, plots and the ablation study: what ``dadhil sim`` and ``dadhil compare`` show.

Imperative shell around :mod:`dadhil.app.sim` and :mod:`dadhil.control.metrics`: it runs
simulations, formats their metrics and writes files. Plots use matplotlib's
Agg backend, so no display is needed.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dadhil.app.sim import SimResult, simulate
from dadhil.config import Scenario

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


def save_json(path: Path, payload: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    tmp.replace(path)


def plot_run(result: SimResult, path: Path) -> None:
    """Angle and reference, tracking error, drive torques and disturbance estimate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    t = result.t
    axes[0].plot(t, result.reference, "k--", lw=1, label="r")
    axes[0].plot(t, result.theta, lw=1.2, label="theta")
    axes[0].set_ylabel("angle [rad]")
    axes[0].legend(loc="upper right")
    axes[1].plot(t, result.error * 1e3, lw=0.8)
    band = result.metrics.get("band_rad", 0.0) * 1e3
    axes[1].axhline(band, color="grey", ls=":", lw=0.8)
    axes[1].axhline(-band, color="grey", ls=":", lw=0.8)
    axes[1].set_ylabel("e = theta - r [mrad]")
    axes[1].set_ylim(-3 * max(band, 1e-3), 3 * max(band, 1e-3))
    axes[2].plot(t, result.tau1, lw=0.8, label="tau1")
    axes[2].plot(t, result.tau2, lw=0.8, label="tau2")
    axes[2].set_ylabel("command [N m]")
    axes[2].legend(loc="upper right")
    axes[3].plot(t, result.disturbance, lw=0.8)
    axes[3].set_ylabel("d estimate [rad/s^2]")
    axes[3].set_xlabel("t [s]")
    c = result.scenario.controller
    fig.suptitle(f"{result.scenario.name}: {c.drive} drive, {c.law}, observer {c.observer}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_compare(results: dict[str, tuple[Variant, SimResult]], path: Path) -> None:
    """|e(t)| of every variant on a log scale: the paper's Figure 5, made honest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(10, 8))
    for variant, res in results.values():
        err = np.abs(res.error)
        axes[0].semilogy(res.t, np.maximum(err, 1e-6), lw=0.8, label=variant.label)
        half = res.t >= res.t[-1] / 2
        axes[1].plot(res.t[half], res.error[half] * 1e3, lw=0.8, label=variant.label)
    any_res = next(iter(results.values()))[1]
    band = any_res.metrics.get("band_rad", 0.0)
    axes[0].axhline(band, color="grey", ls=":", lw=0.8, label="settling band")
    axes[0].set_ylabel("|theta - r| [rad]")
    axes[0].set_ylim(1e-5, 1.0)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[0].set_title(f"{any_res.scenario.name}: tracking error, whole run")
    # Zoom on the designs that settle: the ones without an observer would flatten the rest.
    settled = [r.metrics["rmse_steady_rad"] for _, r in results.values()]
    small = [v for v in settled if v < band] or settled
    lim = max(4.0 * max(small) * 1e3, 0.5)
    axes[1].set_ylim(-lim, lim)
    axes[1].set_ylabel("theta - r [mrad] (clipped)")
    axes[1].set_xlabel("t [s]")
    axes[1].set_title("second half (steady state; backlash shows here)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compare_markdown(scenario: Scenario, results: dict[str, tuple[Variant, SimResult]]) -> str:
    ref = scenario.reference
    events = ", ".join(f"{e.torque_nm:g} N m at {e.time_s:g} s" for e in scenario.disturbances)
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
        "| design | " + " | ".join(title for _, title, _ in METRIC_COLUMNS) + " |",
        "| --- | " + " | ".join("---:" for _ in METRIC_COLUMNS) + " |",
    ]
    for variant, res in results.values():
        cells = [fmt_metric(k, res.metrics.get(k), res.metrics) for k, _, _ in METRIC_COLUMNS]
        lines.append(f"| {variant.label} | " + " | ".join(cells) + " |")
    lines.append(
        f"| the paper's own figures (no reference, no units given) | {PAPER_RMSE:g} | - | "
        f"{PAPER_SETTLING_S:g} | - | - | - |"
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
    """Run every variant, write compare.md, compare.json and compare.png into ``out_dir``."""
    results: dict[str, tuple[Variant, SimResult]] = {}
    for variant in ablation_variants(scenario):
        sc = scenario.with_controller(**variant.changes)
        cb = None if progress is None else (lambda f, v=variant: progress(v.label, f))
        results[variant.key] = (variant, simulate(sc, progress=cb))
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "compare.md").write_text(compare_markdown(scenario, results), encoding="utf-8")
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

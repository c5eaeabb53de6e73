"""``dadhil hil --profile odrive``: the same controller, the drives speaking ODrive CAN Simple.

The emulator plays two ODrive axes (``firmware_sim --profile odrive``) and our load
encoder; the controller arms them the ODrive way and feeds their watchdogs every
cycle. The run must end clean and track like the native profile.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration


def _hil(tmp_path: Path, *args: str, rate_hz: float = 1000.0) -> dict:
    out = tmp_path / "hil.json"
    res = subprocess.run(
        [sys.executable, "-m", "dadhil", "hil", "--profile", "odrive", "--quiet",
         "--json", str(out), *args],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary = json.loads(out.read_text())
    assert summary["cause"] is None and summary["phase"] == "STOPPED"
    periods = round(10 * rate_hz)  # paper: 10 s
    if summary["timing"] == "lockstep":
        assert summary["cycles"] == periods
    else:  # a host stall skips encoder periods (coasted and counted): the run is 10 s all the same
        coasted = summary["lost_encoder_frames"] + summary["skipped_encoder_periods"]
        assert summary["cycles"] + coasted >= periods
        # Most periods had their reading (14 % steal skipped 1,436 of 10,000 periods once).
        assert summary["cycles"] >= 0.7 * periods
    assert summary["emulator"]["profile"] == "odrive"
    assert summary["profile"] == "odrive"  # the controller's side says so too
    assert summary["bus"].startswith("unixcan channel hil ")
    return summary


def test_hil_over_the_odrive_profile_meets_the_native_targets(tmp_path: Path) -> None:
    """Lockstep: the same figures on any host (the native profile's run: RMSE 0.005523,
    second half 0.000433 rad)."""
    summary = _hil(tmp_path, "--timing", "lockstep")
    assert summary["rmse_rad"] <= 0.008  # the native profile's targets on paper
    assert summary["rmse_steady_rad"] <= 0.0015


def test_hil_over_the_odrive_profile_in_realtime_runs_clean(tmp_path: Path, rt) -> None:
    """Realtime: every cycle, both axes armed until the end, no watchdog trip. The
    tracking bound is loose on purpose: on this shared VM the second-half error
    follows the host's load (0.0004 rad quiet, 0.0026 rad with two other jobs
    running); the quiet-host figures are in the README."""
    # 45 ms: host stalls are not this test's subject; still below the axes' 50 ms watchdog.
    summary = _hil(tmp_path, "--encoder-timeout-ms", "45", *rt.rate_args, rate_hz=rt.rate_hz)
    assert summary["rmse_rad"] <= 0.02
    for axis in summary["emulator"]["axes"].values():
        assert not any(axis["trips"].values()), axis


def test_hil_with_the_motor_side_angle_tracks_the_load_through_the_backlash(
    tmp_path: Path,
) -> None:
    """``--angle-source motor``: the controller reads the mean of both axes' estimates
    (through the gear), the emulator sends them with every ENC_POS, and the load
    encoder, still on the bus, says how the load tracked. Lockstep: the figures are
    the same on any host (measured, 10 s of paper: RMSE 0.005508 rad, second half
    0.000419 rad, the reading's own RMSE 0.005520 rad; the load encoder's run
    0.005520 / 0.000432 rad)."""
    out = tmp_path / "hil.json"
    res = subprocess.run(
        [sys.executable, "-m", "dadhil", "hil", "--profile", "odrive", "--angle-source",
         "motor", "--timing", "lockstep", "--quiet", "--json", str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary = json.loads(out.read_text())
    assert summary["cause"] is None and summary["phase"] == "STOPPED"
    assert summary["cycles"] == 10_000
    assert summary["angle_source"] == "motor"
    assert summary["tracking_of"] == "ENC_POS"  # the load encoder, not the reading
    assert summary["emulator"]["sent"]["Axis1_Get_Encoder_Estimates"] >= 10_000
    assert summary["rmse_rad"] <= 0.0065
    assert summary["rmse_steady_rad"] <= 0.0006
    assert summary["reading_rmse_rad"] == pytest.approx(summary["rmse_rad"], abs=5e-4)

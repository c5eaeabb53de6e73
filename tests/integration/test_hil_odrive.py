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


def test_hil_over_the_odrive_profile_tracks_like_the_native_one(tmp_path: Path) -> None:
    out = tmp_path / "hil.json"
    res = subprocess.run(
        [sys.executable, "-m", "dadhil", "hil", "--profile", "odrive", "--quiet",
         "--json", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary = json.loads(out.read_text())
    assert summary["cause"] is None and summary["phase"] == "STOPPED"
    assert summary["cycles"] == 10_000  # paper: 10 s at 1 kHz
    assert summary["emulator"]["profile"] == "odrive"
    assert summary["rmse_rad"] <= 0.008  # the native profile's targets on paper
    assert summary["rmse_steady_rad"] <= 0.0015

"""The emulator as a process on a private unixcan bus, for the tests that script its peer.

Shared by ``test_emulator.py`` (our DBC) and ``test_emulator_odrive_bus.py`` (ODrive
CAN Simple), on the private bus directory of conftest's ``bus_dir``: the process
started with a ``--json`` summary (:func:`start_emulator`), and its end, summary read
back as the HIL parent reads it (:meth:`Emulator.finish`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_sim.summary import EmulatorSummary


@dataclass
class Emulator:
    proc: subprocess.Popen[str]
    summary_path: Path
    returncode: int | None = None
    stdout: str = ""
    stderr: str = ""
    summary: dict[str, Any] = field(default_factory=dict)  # the --json object, as written
    typed: EmulatorSummary | None = None  # the same, read back as the HIL parent does

    def finish(self, sig: int | None = signal.SIGTERM, timeout: float = 30.0) -> Emulator:
        if sig is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.stdout, self.stderr = self.proc.communicate()
        self.returncode = self.proc.returncode
        if self.summary_path.exists():
            self.summary = json.loads(self.summary_path.read_text())
            self.typed = EmulatorSummary.from_dict(self.summary)
            assert self.typed.to_dict() == self.summary  # nothing lost on the way back
        return self


def start_emulator(base: str, channel: str, *args: str) -> Emulator:
    """``python -m firmware_sim -i unixcan -c CHANNEL --json ... ARGS`` on the bus in ``base``."""
    summary = Path(base) / f"{channel}-summary.json"
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": base}
    cmd = [sys.executable, "-m", "firmware_sim", "-i", "unixcan", "-c", channel]
    cmd += ["--json", str(summary), *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return Emulator(proc, summary)


def assert_clean_exit(emulator: Emulator, base: str, channel: str) -> None:
    """Exit 0, the summary printed and written, and the unixcan socket removed."""
    assert emulator.returncode == 0, emulator.stderr
    assert "firmware_sim summary" in emulator.stdout
    assert emulator.typed is not None, "no --json summary"
    assert not list((Path(base) / channel).glob("*.sock")), "the unixcan socket was not removed"

"""Every command line the README lists, run as written (so the README cannot rot).

Each line of a ``sh`` block runs in bash from the repository's root. A line marked
``[needs: ...]`` is skipped with that reason; ``[runs until Ctrl-C]`` must still
run after a few seconds and end cleanly on SIGINT; ``[exits 1]`` must exit 1;
every other line must exit 0. Lines of the Quick start are CI's own commands.
The scenario template must load as a scenario, and the fault table must list
every fault kind with an example that parses.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dadhil.config import FAULTS, load_scenario
from firmware_sim.faults import parse_fault_option

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text(encoding="utf-8")
QUICK_START = README[README.index("## Quick start") : README.index("## Commands")]


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def _lines() -> list[str]:
    out = []
    for block in _blocks("sh"):
        if block in QUICK_START:
            continue
        out += [line for line in block.splitlines() if line.strip()]
    return out


LINES = _lines()


def _env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    bus = tmp_path / "bus"
    bus.mkdir(mode=0o700, exist_ok=True)
    env["DADHIL_UNIXCAN_DIR"] = str(bus)  # private: no clash with other tests' bench0
    env.pop("VIRTUAL_ENV", None)
    # A fresh shell: only the system's PATH, the README's own `source` line adds the venv.
    env["PATH"] = os.pathsep.join(
        p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(sys.prefix)
    )
    return env


def _shell(line: str) -> list[str]:
    # Every line is run after the README's first line, as a reader's shell would be.
    return ["bash", "-c", f"source .venv/bin/activate && {line}"]


def test_the_readme_lists_commands():
    assert len(LINES) >= 10, LINES  # or the tests below check nothing
    assert LINES[0].startswith("source .venv/bin/activate")


@pytest.mark.parametrize("line", LINES, ids=[line.split("#")[0].strip()[:60] for line in LINES])
def test_a_readme_command_works_as_written(line, tmp_path):
    mark = re.search(r"\[(needs: [^\]]+|runs until Ctrl-C|exits 1)\]", line)
    kind = mark.group(1) if mark else ""
    if kind.startswith("needs:"):
        pytest.skip(kind)
    (ROOT / "out").mkdir(exist_ok=True)
    if kind == "runs until Ctrl-C":
        p = subprocess.Popen(
            _shell(line), cwd=ROOT, env=_env(tmp_path), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip
        time.sleep(8.0)
        assert p.poll() is None, p.communicate()
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
        assert p.returncode in (0, 130, -signal.SIGINT), err
        assert "Traceback" not in err, err
        return
    expected = 1 if kind == "exits 1" else 0
    for _attempt in range(3):
        p = subprocess.run(
            _shell(line), cwd=ROOT, env=_env(tmp_path), capture_output=True, text=True, timeout=600
        )
        if not (expected == 0 and p.returncode == 1 and _ended_by_a_host_stall(p.stderr)):
            break
    assert p.returncode == expected, f"{line}\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}"
    assert "Traceback" not in p.stderr, p.stderr


# The timing rules a host stall trips (README, "This machine stalls"): the encoder's
# timeout, the drives' command watchdog (native TIMEOUT, ODrive WATCHDOG_TIMER_EXPIRED)
# and heartbeat timeout. A realtime run that one of them ended is the rule working on
# a stalled host, not the command failing: it is run again, three times in all.
# Any other end (another SAFE cause, exit 2, a traceback) fails at once.
_STALL_FAULT = re.compile(
    r"^dadhil: fault: (encoder timeout|DRV\d .*(TIMEOUT|HEARTBEAT|WATCHDOG_TIMER_EXPIRED))",
    flags=re.M,
)


def _ended_by_a_host_stall(stderr: str) -> bool:
    return _STALL_FAULT.search(stderr) is not None


def test_only_the_timing_rules_count_as_a_host_stall():
    assert _ended_by_a_host_stall("dadhil: fault: encoder timeout: no valid ENC_POS for 26.3 ms")
    assert _ended_by_a_host_stall("dadhil: fault: DRV2 FAULT (TIMEOUT)")
    assert _ended_by_a_host_stall(
        "dadhil: fault: DRV1 (ODrive node 1) axis error 0x800 (WATCHDOG_TIMER_EXPIRED)"
    )
    assert not _ended_by_a_host_stall("dadhil: fault: implausible encoder jump: 0.0583 rad")
    assert not _ended_by_a_host_stall("dadhil: fault: tracking error 0.6 rad beyond ...")
    assert not _ended_by_a_host_stall("dadhil: error: --duration: must be > 0")


def test_the_scenario_template_is_a_scenario(tmp_path):
    (template,) = _blocks("toml")
    path = tmp_path / "template.toml"
    path.write_text(template, encoding="utf-8")
    scenario = load_scenario(str(path))
    assert scenario.plant.backlash_half_gap_rad == 0.05
    assert [e.torque_nm for e in scenario.disturbances] == [0.3]
    assert [f.kind for f in scenario.faults] == ["encoder_noise"]


def test_the_fault_table_lists_every_kind_with_an_example_that_parses():
    for kind in FAULTS:
        row = re.search(rf"^\| `{kind}` \| .* \| `--fault ([^`]+)` \|$", README, flags=re.M)
        assert row is not None, f"fault kind {kind} is not in the README's table"
        assert parse_fault_option(row.group(1)).kind == kind

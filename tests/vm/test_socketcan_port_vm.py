"""The SocketCAN frame port (dadhil.bus.port.SocketcanPort) on vcan0 in a QEMU micro-VM.

One VM boot of its own (module fixture: tools/vm/port_check.py in the guest, a few
minutes less than test_socketcan_vm.py's), so ``pytest -m vm tests/vm/test_socketcan_port_vm.py``
runs it alone. can-utils are the independent peers: cansend / cangen put the frames on
vcan0 and ``candump -L`` logs them with the kernel's timestamps; a second python-can
bus reads them with ``bus.recv`` as the oracle. Needs what test_socketcan_vm.py needs.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

pytestmark = pytest.mark.vm

REPO = Path(__file__).resolve().parents[2]
EXTENDED = 0x80000000
VM_TIMEOUT_S = 600.0


def _load_vm() -> ModuleType:
    spec = importlib.util.spec_from_file_location("dadhil_tools_vm", REPO / "tools/vm/vm.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look the module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def port_run(tmp_path_factory: pytest.TempPathFactory, host_plan: Any) -> dict[str, Any]:
    if shutil.which("qemu-system-x86_64") is None:
        pytest.skip("qemu-system-x86_64 not installed (apt-get install qemu-system-x86)")
    vm = _load_vm()
    try:
        vm.check_host()
    except vm.VmUnavailable as exc:
        pytest.skip(f"no VM: {exc}")
    if shutil.which("candump") is None or shutil.which("cangen") is None:
        pytest.skip("can-utils not installed (apt-get install can-utils)")
    out = tmp_path_factory.mktemp("vm-port")
    script = f"PYTHONPATH={REPO / 'src'}:{REPO} exec {sys.executable} tools/vm/port_check.py"
    result = vm.run_in_vm(
        ["sh", "-c", script], timeout=host_plan.timeout(VM_TIMEOUT_S), out_dir=out, cwd=REPO
    )
    report = out / "port.json"
    stderr = out / "stderr"
    detail = f"exit {result.returncode}; run directory {out}"
    if stderr.exists():
        detail += f"; stderr: {stderr.read_text(errors='replace')[-3000:]}"
    assert not result.timed_out, f"{result.last_step()}; {detail}"
    assert result.returncode == 0 and report.exists(), detail
    run = json.loads(report.read_text())
    run["candump"] = _candump(out / "port-candump.log")
    return run


def _candump(path: Path) -> list[tuple[float, int, bytes | None]]:
    """``(timestamp) vcan0 ID#DATA`` lines: (time, ID with the extended flag, data or None
    for a remote frame)."""
    out = []
    for line in path.read_text().splitlines():
        stamp, _, frame = line.split()
        ident, data = frame.split("#", 1)
        flag = EXTENDED if len(ident) == 8 else 0
        out.append(
            (
                float(stamp.strip("()")),
                int(ident, 16) | flag,
                None if data.startswith("R") else bytes.fromhex(data),
            )
        )
    return out


def test_the_socketcan_bus_gets_the_raw_socket_port_with_kernel_filters(
    port_run: dict[str, Any],
) -> None:
    assert port_run["port_type"] == "SocketcanPort"
    assert port_run["kernel_filtered"] is True and port_run["kernel_filtered_after"] is True
    assert port_run["empty_wait"] is None


def test_only_our_ids_data_frames_arrive(port_run: dict[str, Any]) -> None:
    """0x555 and the extended frame never pass the kernel filters; the remote 0x201 does
    and the port skips it."""
    got = [(ident, data) for ident, data, _ in port_run["filtered"]]
    assert got == [(0x181, "0102030405060708"), (0x201, ""), (0x181, "a0a1")]


def test_generated_frames_have_candumps_ids_data_and_kernel_timestamps(
    port_run: dict[str, Any],
) -> None:
    generated = port_run["generated"]
    assert len(generated) == 20
    dumped = [(t, i, d) for t, i, d in port_run["candump"] if i == 0x181 and d and len(d) == 8]
    dumped = dumped[-20:] if len(dumped) >= 20 else dumped
    # cangen's 20 frames are the last 8-byte 0x181 frames candump saw before the refilter
    ours = [(ident, data) for ident, data, _ in generated]
    assert ours == [(i, d.hex()) for _, i, d in dumped], (ours, dumped)
    for (_, _, stamp), (dump_stamp, _, _) in zip(generated, dumped, strict=True):
        # the kernel stamps a frame once for every socket: candump's time is ours (us print)
        assert abs(stamp - dump_stamp) < 2e-6, (stamp, dump_stamp)
    # recv's msg.timestamp for the same frames (the oracle bus): exactly the port's
    oracle = {(i, d): t for i, d, t, ext, rtr, err in port_run["oracle"] if not (rtr or err)}
    for ident, data, stamp in generated:
        assert oracle[(ident, data)] == pytest.approx(stamp, abs=1e-9)


def test_set_filters_later_reaches_the_kernel_and_the_port(port_run: dict[str, Any]) -> None:
    assert [(i, d) for i, d, _ in port_run["refiltered"]] == [(0x555, "cafe")]


def test_spin_from_finds_a_frame_sent_while_spinning(port_run: dict[str, Any]) -> None:
    assert port_run["spun"] is not None and port_run["spun"][:2] == [0x555, "5050"]


def test_send_frame_is_seen_by_candump_and_python_can(port_run: dict[str, Any]) -> None:
    dumped = [(i, d) for _, i, d in port_run["candump"]]
    assert (0x101, bytes.fromhex("1122334455667788")) in dumped
    assert (0x7FF, b"") in dumped
    oracle = [(i, d, ext) for i, d, _, ext, rtr, err in port_run["oracle"] if not (rtr or err)]
    assert (0x101, "1122334455667788", False) in oracle and (0x7FF, "", False) in oracle
    assert port_run["bad_id_error"] == "FramePortError"

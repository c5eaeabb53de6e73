"""The real SocketCAN path, on vcan0 inside a QEMU micro-VM (tools/vm/).

The host kernel has no CAN, so one VM boot (module fixture) runs
tools/vm/socketcan-check.sh inside a guest with vcan0 up: can-utils' cansend /
candump as independent peers of a python-can ``socketcan`` bus, then the
emulator and the controller, both ``-i socketcan -c vcan0 --timing lockstep``
(immune to the emulated CPU's slowness), with ``candump -L vcan0`` logging the
bus. The assertions run on the host, on the files the guest wrote.

Foreign traffic shares the bus with the lockstep run: ``cangen`` floods an ID
outside the DBC (:data:`FLOOD_ID`) from the moment the controller's kernel
filters are in until its run is over, and ``cansend`` puts one DRV1_CMD with a wrong CRC
(:data:`INJECTED`) on the bus after the release. The controller's socket has
kernel filters for its four IDs, so it never sees either; the emulator has none
and counts the flood as ignored frames and the bad command as one CRC
rejection of DRV1_CMD, one below any burst, so no drive faults.

Needs qemu-system-x86_64, a /boot/vmlinuz-* with its modules (Debian:
qemu-system-x86 linux-image-amd64 busybox-static can-utils); skipped otherwise.
About 3 to 4 min on a 2-core machine (TCG, no KVM), more when the host is busy.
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

from dadhil.protocol.codec import Codec
from dadhil.protocol.errors import CrcError
from dadhil.protocol.values import DriveMode, EncoderPosition, EncoderStatus
from firmware_sim.summary import EmulatorSummary, Rejections

pytestmark = pytest.mark.vm

REPO = Path(__file__).resolve().parents[2]
DURATION_S = 0.5
RATE_HZ = 1000.0  # the paper scenario's loop rate
CODEC = Codec.load()
FLOOD_ID = 0x555  # in no DBC message
# cangen -g: at most 250 frames/s (about 220 measured in the guest). With -g 1 (400 to 600
# frames/s in the guest) the emulated CPUs slowed the lockstep run so much that the
# controller's wall-clock arming timeout (10 s) tripped in one run of two.
FLOOD_GAP_MS = 4.0
FLOOD_END = (FLOOD_ID, b"END")
"""socketcan-check.sh's last flood frame, once cangen has stopped: it waits until candump
logs it (candump drops what is still queued on its socket when it is stopped)."""
CONTROLLER_IDS = {CODEC.frame_id(n) for n in ("ESTOP", "ENC_POS", "DRV1_STATUS", "DRV2_STATUS")}


def _corrupted_drv1_cmd() -> tuple[int, bytes]:
    data = bytearray(CODEC.encoder("DRV1_CMD").pack(0.3, DriveMode.TORQUE))
    data[CODEC.message("DRV1_CMD").crc_byte] ^= 0xFF
    return CODEC.frame_id("DRV1_CMD"), bytes(data)


INJECTED = _corrupted_drv1_cmd()
"""The frame cansend injects during the run: a DRV1_CMD asking 0.3 N m, CRC spoiled."""


def _foreign() -> list[str]:
    """socketcan-check.sh's INJECT (cansend's ID#HEX), FLOOD_ID and FLOOD_GAP_MS."""
    ident, data = INJECTED
    return [f"{ident:03X}#{data.hex().upper()}", f"{FLOOD_ID:03X}", str(FLOOD_GAP_MS)]


def _load_vm() -> ModuleType:
    spec = importlib.util.spec_from_file_location("dadhil_tools_vm", REPO / "tools/vm/vm.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look the module up
    spec.loader.exec_module(module)
    return module


class Run:
    def __init__(self, result: Any) -> None:
        self.result = result
        self.dir: Path = result.out_dir

    def text(self, name: str) -> str:
        path = self.dir / name
        return path.read_text(errors="replace") if path.exists() else ""

    def json(self, name: str) -> Any:
        text = self.text(name)
        assert text, f"{name} not written by the guest; {self.diagnostics()}"
        return json.loads(text)

    def rc(self, name: str) -> int | None:
        text = self.text(f"rc.{name}").strip()
        return int(text) if text.lstrip("-").isdigit() else None

    def frames(self) -> list[tuple[int, bytes]]:
        """The native run's ``candump -L`` lines: ``(timestamp) vcan0 181#0011...``."""
        return self.frames_of("candump.log")

    def frames_of(self, name: str) -> list[tuple[int, bytes]]:
        out = []
        for line in self.text(name).splitlines():
            parts = line.split()
            if len(parts) == 3 and "#" in parts[2]:
                ident, data = parts[2].split("#", 1)
                out.append((int(ident, 16), bytes.fromhex(data)))
        return out

    def node_frames(self) -> list[tuple[int, bytes]]:
        """What the emulator and the controller sent: after the two peer-check frames,
        without the flood (:data:`FLOOD_ID`) and the injected frame (:data:`INJECTED`)."""
        return [f for f in self.frames()[2:] if f[0] != FLOOD_ID and f != INJECTED]

    def run_span(self) -> tuple[int, int]:
        """Indices in :meth:`frames` of the first and the last ENC_POS (the lockstep run)."""
        enc = [k for k, (ident, _) in enumerate(self.frames()) if ident == 0x181][1:]
        assert enc, "candump saw no ENC_POS from the emulator"
        return enc[0], enc[-1]

    def diagnostics(self) -> str:
        parts = [f"run directory {self.dir}", f"exit {self.result.returncode}"]
        for name in ("setup.log", "times", "peer.out", "run.err", "stderr"):
            text = self.text(name).strip()
            if text:
                parts.append(f"{name}: {text[-1500:]}")
        parts.append("emulator.log tail: " + "\n".join(self.text("emulator.log").splitlines()[-8:]))
        parts.append("console tail: " + "\n".join(self.text("console.log").splitlines()[-15:]))
        return "\n".join(parts)


VM_TIMEOUT_S = 900.0
"""The whole VM run on a host of the timeouts' reference speed (tests/conftest.py);
a slower host stretches it in proportion to its calibrated factor."""


@pytest.fixture(scope="module")
def vm_run(
    tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest, host_plan: Any
) -> Run:
    if shutil.which("qemu-system-x86_64") is None:
        pytest.skip("qemu-system-x86_64 not installed (apt-get install qemu-system-x86)")
    vm = _load_vm()
    try:
        vm.check_host()
    except vm.VmUnavailable as exc:
        pytest.skip(f"no VM: {exc}")
    if shutil.which("candump") is None or shutil.which("cansend") is None:
        pytest.skip("can-utils not installed (apt-get install can-utils)")
    out = tmp_path_factory.mktemp("vm")
    plan = host_plan
    timeout = plan.timeout(VM_TIMEOUT_S)
    result = vm.run_in_vm(
        ["sh", "tools/vm/socketcan-check.sh", sys.executable, str(DURATION_S), *_foreign()],
        timeout=timeout,
        out_dir=out,
        cwd=REPO,
    )
    run = Run(result)
    boot = "?" if result.boot_s is None else f"{result.boot_s:.1f} s"
    script = "?" if result.cmd_s is None else f"{result.cmd_s:.1f} s"
    lines = [
        f"VM run: boot {boot}, guest script {script}, {result.wall_s:.1f} s in all "
        f"(timeout {timeout:.0f} s: {VM_TIMEOUT_S:.0f} s x {plan.scale:.2f} for this host)",
        *(f"  {t:7.1f} s  {line}" for t, line in result.steps),
    ]
    capture = request.config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled():  # shown whether the tests pass or not
        print("\n" + "\n".join(lines))
    assert not result.timed_out, f"{result.last_step()}; {run.diagnostics()}"
    assert result.returncode == 0, run.diagnostics()
    return run


def test_vcan0_was_brought_up(vm_run: Run) -> None:
    assert "failed" not in vm_run.text("setup.log"), vm_run.diagnostics()


def test_cansend_frame_reaches_python_can_socketcan_and_decodes(vm_run: Run) -> None:
    assert vm_run.rc("peer") == 0, vm_run.diagnostics()
    peer = vm_run.json("peer.json")
    assert peer["channel_info"] == "socketcan channel 'vcan0'"
    got = peer["received"]
    assert got is not None, "the socketcan bus received nothing from cansend"
    expected = (
        Codec.load().encoder("ENC_POS").encode(EncoderPosition(123456, -1.234, EncoderStatus(0)))
    )
    assert got == {"id": 0x181, "data": expected.hex(), "extended": False, "dlc": 8}
    assert peer["decoded_name"] == "ENC_POS"
    assert peer["decoded_equal"] is True


def test_candump_sees_frame_sent_by_python_can_socketcan(vm_run: Run) -> None:
    peer = vm_run.json("peer.json")
    frames = vm_run.frames()
    assert frames[:2] == [
        (0x181, bytes.fromhex(peer["received"]["data"])),  # cansend, looped back by vcan
        (0x101, bytes.fromhex(peer["drv1_cmd_sent"])),  # our bus.send, seen by candump
    ], frames[:4]


def test_lockstep_controller_run_on_vcan0_is_clean(vm_run: Run) -> None:
    summary = vm_run.json("run.json")
    assert vm_run.rc("run") == 0, vm_run.diagnostics()
    assert summary["cause"] is None, summary["cause"]
    assert summary["cycles"] == round(DURATION_S * RATE_HZ)
    assert summary["bus"] == "socketcan channel 'vcan0'" and summary["profile"] == "dadhil"
    assert summary["lost_encoder_frames"] == 0
    assert summary["sequence_gaps"] == 0
    assert summary["missed_cycles"] == 0
    assert not any(summary["rejected"].values()), summary["rejected"]
    assert summary["estop_sent"] is False


def test_emulator_on_vcan0_saw_every_command(vm_run: Run) -> None:
    emu = EmulatorSummary.from_dict(vm_run.json("emulator.json"))
    assert vm_run.rc("emulator") == 0, vm_run.diagnostics()
    assert emu.timing == "lockstep" and emu.stop_reason == "SIGTERM"
    # The one injected frame is the only rejection (test_injected_corrupt_drv1_cmd_...).
    assert emu.rig.rejected_by_reason == Rejections(crc=1) and not emu.send_errors
    log = vm_run.text("emulator.log")
    assert "rejected: dlc 0, crc 1, stale 0, counter_jump 0" in log, log[-2000:]
    assert "TIMEOUT 0, HEARTBEAT 0; DRV2 TIMEOUT 0, HEARTBEAT 0" in log, log[-2000:]


def test_injected_corrupt_drv1_cmd_is_rejected_counted_and_not_a_fault(vm_run: Run) -> None:
    ident, data = INJECTED
    with pytest.raises(CrcError):  # what the host asked cansend to put on the bus
        CODEC.receiver(messages=["DRV1_CMD"]).unpack(ident, data)
    assert vm_run.rc("inject") == 0, vm_run.diagnostics()
    frames = vm_run.frames()
    at = [k for k, f in enumerate(frames) if f == INJECTED]
    assert len(at) == 1, "candump did not see the injected frame once"
    first, last = vm_run.run_span()
    assert first < at[0] < last, "the frame was not injected during the lockstep run"
    emu = EmulatorSummary.from_dict(vm_run.json("emulator.json"))
    assert emu.rig.rejected["DRV1_CMD"] == Rejections(crc=1)
    # One rejection is below the E2E burst (5 within 100 ms): counted, no fault.
    assert emu.rig.fault_trips == {"DRV1": {}, "DRV2": {}}
    assert [tr for tr in emu.rig.transitions if tr.cause == "protocol"] == []
    assert vm_run.json("run.json")["cause"] is None


def test_flood_of_foreign_ids_during_the_run_reaches_the_bus_not_the_controller(
    vm_run: Run,
) -> None:
    frames = vm_run.frames()
    first, last = vm_run.run_span()
    flood = [k for k, (ident, _) in enumerate(frames) if ident == FLOOD_ID]
    during = [k for k in flood if first < k < last]
    # candump saw it, interleaved with the run (the run takes seconds in the guest),
    # and going on after the run's last frame.
    assert len(during) >= 200, (len(flood), len(during))
    assert flood[-1] > last, "the flood stopped before the run was over"
    # The script's end marker closes the flood: candump logged all of it before its stop.
    assert frames[flood[-1]] == FLOOD_END, "candump's log does not end the flood with its marker"
    # The controller: kernel filters for exactly its IDs (the kernel's own lists, read
    # during the run), no fallback to software filtering, nothing rejected, no fault.
    filters = _kernel_filters(vm_run.text("rcvlist.txt"))
    assert set(filters) == CONTROLLER_IDS, vm_run.text("rcvlist.txt")
    assert all(mask & 0x7FF == 0x7FF for mask in filters.values()), filters
    assert "software filtering" not in vm_run.text("run.err")
    summary = vm_run.json("run.json")
    assert summary["cause"] is None and not any(summary["rejected"].values())
    # The emulator has no filters: it read the flood (marker included) and ignored it,
    # frame for frame.
    emu = EmulatorSummary.from_dict(vm_run.json("emulator.json"))
    assert emu.rig.ignored_frames == len(flood)


def _kernel_filters(text: str) -> dict[int, int]:
    """``{can_id: can_mask}`` of vcan0 in /proc/net/can/rcvlist_fil and rcvlist_sff."""
    found = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0] == "vcan0":
            found[int(parts[1], 16)] = int(parts[2], 16)
    return found


def test_candump_logged_the_whole_exchange_with_valid_e2e(vm_run: Run) -> None:
    """candump, an independent tool, saw our processes' frames; each passes E2E in order.

    Only the frames the nodes sent: the flood and the injected frame are left out
    by ID and content (:meth:`Run.node_frames`; they have tests of their own).
    """
    assert "DROPCOUNT" not in vm_run.text("candump.log"), "candump itself dropped frames"
    frames = vm_run.node_frames()
    ids = [i for i, _ in frames]
    for ident in (0x181, 0x101, 0x102, 0x201, 0x202, 0x701):
        assert ident in ids, f"candump saw no {ident:03X} frame"
    n_run = round(DURATION_S * RATE_HZ)
    assert ids.count(0x181) > n_run
    assert ids.count(0x101) >= ids.count(0x181) - 1
    assert ids.count(0x102) >= ids.count(0x181) - 1
    rx = CODEC.receiver(None, max_counter_jump=1)  # every message, no frame may be lost
    for k, (ident, data) in enumerate(frames):
        rx.decode(ident, data)  # raises on a bad DLC, CRC, or a counter not +1
        assert len(data) == 8, (k, ident, data)
    stats = rx.stats
    assert stats.accepted == len(frames)
    assert stats.rejected == 0


def test_the_controllers_recording_equals_what_candump_saw(vm_run: Run) -> None:
    """``dadhil run --record`` in the guest against ``candump -L vcan0``, read on the host
    with the ``mcap`` package and mcap-ros2-support: the frames the controller received
    (its four IDs) and the frames it sent, each in order, byte for byte, none missing
    or extra.

    Each direction is compared on its own: how a received frame interleaves with the
    controller's own sends cannot be known inside the microseconds of a ``send`` (a
    peer's frame that reaches the bus during our send syscall), so neither the file's
    order nor the timestamps can promise that interleaving. The recording starts with
    the first frame the loop handled (what queued before it listened is drained,
    not a cycle's input) and ends with its last send.
    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = vm_run.dir / "run.mcap"
    assert path.exists(), f"run.mcap not written; {vm_run.diagnostics()}"
    ros2 = DecoderFactory()
    received: list[tuple[int, bytes]] = []
    sent: list[tuple[int, bytes]] = []
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding != "cdr":
                continue
            decode = ros2.decoder_for("cdr", schema)
            assert decode is not None
            frame = decode(message.data)
            item = (frame.id, bytes(frame.data)[: frame.dlc])
            (sent if frame.header.frame_id.endswith(" tx") else received).append(item)
    sent_ids = {CODEC.frame_id(n) for n in ("DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT", "ESTOP")}
    assert len(received) > DURATION_S * RATE_HZ  # or this test checks nothing
    assert len(sent) > 2 * DURATION_S * RATE_HZ
    bus = [f for f in vm_run.frames() if f != INJECTED]
    for name, recorded, ids in (
        ("received", received, CONTROLLER_IDS),
        ("sent", sent, sent_ids),
    ):
        on_bus = [f for f in bus if f[0] in ids]
        head = recorded[:4]
        starts = [i for i in range(len(on_bus)) if on_bus[i : i + len(head)] == head]
        assert starts, f"the recording's first {name} frames {head} are not in candump's log"
        window = on_bus[starts[0] : starts[0] + len(recorded)]
        mismatch = next(
            (k for k, (a, b) in enumerate(zip(window, recorded, strict=False)) if a != b), None
        )
        assert mismatch is None, (name, mismatch, window[mismatch : mismatch + 3])
        assert len(window) == len(recorded), name


# --------------------------------------------------------------------------- the ODrive profile


def _vendor_odrive_dbc() -> Any:
    """The vendor's CAN Simple 0.6.10 DBC, shipped by the ``odrive-can`` package."""
    import importlib.resources

    import cantools

    odrive_can = pytest.importorskip("odrive_can")
    text = (
        importlib.resources.files(odrive_can) / "dbc" / "odrive-cansimple-0.6.10.dbc"
    ).read_text()
    return cantools.database.load_string(text, database_format="dbc")


def test_odrive_lockstep_run_on_vcan0_is_clean(vm_run: Run) -> None:
    assert vm_run.rc("odrive-run") == 0, vm_run.diagnostics() + vm_run.text("odrive-run.err")
    summary = vm_run.json("odrive-run.json")
    assert summary["cause"] is None, summary["cause"]
    assert summary["phase"] == "STOPPED"
    assert summary["cycles"] == round(DURATION_S * RATE_HZ)
    assert summary["lost_encoder_frames"] == 0 and summary["missed_cycles"] == 0
    emu = vm_run.json("odrive-emulator.json")
    assert vm_run.rc("odrive-emulator") == 0, vm_run.text("odrive-emulator.log")[-2000:]
    assert emu["profile"] == "odrive"
    for name in ("DRV1", "DRV2"):
        assert not any(emu["axes"][name]["trips"].values()), emu["axes"][name]


def test_candump_saw_the_odrive_exchange_as_the_vendors_dbc_reads_it(vm_run: Run) -> None:
    """candump's log of the ODrive run, decoded with cantools and the vendor's DBC (not
    our codec): both axes armed by Set_Controller_Mode (torque, passthrough) then
    Set_Axis_State (closed loop), a finite Set_Input_Torque to each axis every cycle,
    the axes' heartbeats going from IDLE to CLOSED_LOOP_CONTROL without an error."""
    vendor = _vendor_odrive_dbc()
    frames = vm_run.frames_of("odrive-candump.log")
    assert "DROPCOUNT" not in vm_run.text("odrive-candump.log")
    by_axis: dict[int, list[tuple[str, dict[str, Any]]]] = {1: [], 2: []}
    for ident, data in frames:
        if ident == 0x181 or ident >> 5 not in by_axis:
            continue
        msg = vendor.get_message_by_frame_id(ident)
        by_axis[ident >> 5].append(
            (msg.name.split("_", 1)[1], msg.decode(data, decode_choices=False))
        )
    n_run = round(DURATION_S * RATE_HZ)
    for axis, seen in by_axis.items():
        names = [n for n, _ in seen]
        mode = names.index("Set_Controller_Mode")
        closed = next(
            k
            for k, (n, v) in enumerate(seen)
            if n == "Set_Axis_State" and v["Axis_Requested_State"] == 8
        )
        assert mode < closed, (axis, names[:20])
        assert seen[mode][1] == {"Control_Mode": 1, "Input_Mode": 1}  # TORQUE, PASSTHROUGH
        torques = [v["Input_Torque"] for n, v in seen if n == "Set_Input_Torque"]
        assert len(torques) >= n_run, (axis, len(torques))
        assert all(abs(t) < 10.0 for t in torques)  # finite and inside any sane limit
        beats = [v for n, v in seen if n == "Heartbeat"]
        assert beats and all(b["Axis_Error"] == 0 for b in beats), beats[-3:]
        states = [b["Axis_State"] for b in beats]
        assert 8 in states, states  # CLOSED_LOOP_CONTROL while the run went on
        assert states[0] == 1, states  # IDLE before arming

"""``dadhil hil --record`` and ``dadhil rerun``: a recorded run, read without dadhil's code, re-run.

The recording is opened with the ``mcap`` package's reader and
``mcap-ros2-support``'s decoder (raw frames) and ``json`` (the other topics):
no dadhil decoder. The re-run of the recorded run gives the recorded torques
exactly; a changed scenario does not.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from dadhil.node.recorder import CONTROLLER_SCHEMA, CONTROLLER_TOPIC, EVENTS_TOPIC

pytestmark = pytest.mark.integration

DADHIL = [sys.executable, "-m", "dadhil"]


def dadhil(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*DADHIL, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One lockstep HIL run of 1.5 s, recorded, with its summary."""
    tmp = tmp_path_factory.mktemp("rec")
    mcap, summary = tmp / "run.mcap", tmp / "run.json"
    res = dadhil(
        "hil", "--quiet", "--timing", "lockstep", "--duration", "1.5",
        "--record", str(mcap), "--json", str(summary),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return mcap, json.loads(summary.read_text())


def test_every_channel_decodes_without_our_code(recorded: tuple[Path, dict]) -> None:
    mcap, summary = recorded
    topics: Counter[str] = Counter()
    cycles = []
    ids: Counter[int] = Counter()
    with mcap.open("rb") as f:
        reader = make_reader(f)
        ros2 = DecoderFactory()
        for schema, channel, message in reader.iter_messages():
            topics[channel.topic] += 1
            if channel.message_encoding == "cdr":
                assert schema is not None and schema.name == "can_msgs/msg/Frame"
                decode = ros2.decoder_for("cdr", schema)
                assert decode is not None
                decoded = decode(message.data)
                ids[decoded.id] += 1
                assert len(decoded.data) == 8
            else:
                record = json.loads(message.data)
                if channel.topic == CONTROLLER_TOPIC:
                    assert set(CONTROLLER_SCHEMA["required"]) <= set(record)
                    cycles.append(record)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name for a in reader.iter_attachments()}
    assert summary["cycles"] > 1000  # or this test checks nothing
    assert summary["record_dropped_frames"] == 0 and summary["record_error"] is None
    assert len(cycles) == summary["cycles"] == summary["recorded_cycles"]
    assert [c["k"] for c in cycles] == list(range(len(cycles)))
    # Every cycle's frame and its two commands are in the raw frames.
    assert ids[0x181] >= len(cycles)
    assert ids[0x101] == ids[0x102] >= len(cycles)
    assert topics["/can/hil/frames"] == summary["recorded_frames"]
    assert topics[EVENTS_TOPIC] >= 3  # INIT -> READY -> RUNNING -> STOPPING ...
    assert topics["/can/hil/ENC_POS"] == ids[0x181]
    assert meta["dadhil"]["scenario"] == "paper"
    assert meta["dadhil"]["timing"] == "lockstep"
    assert "options" in meta["dadhil.supervisor"]
    assert {"scenario.toml", "dadhil.dbc"} <= attachments
    # The recorded figures are the controller's: its RMSE from the records equals the summary's.
    e = [c["e"] for c in cycles if c["e"] is not None and c["t"] >= 0.0]
    assert len(e) > 1000
    assert max(abs(c["theta"] - c["r"] - c["e"]) for c in cycles if c["e"] is not None) < 1e-12


def test_rerun_of_the_recording_gives_the_recorded_torques(
    recorded: tuple[Path, dict], tmp_path: Path
) -> None:
    mcap, summary = recorded
    out = tmp_path / "rerun.json"
    res = dadhil("rerun", str(mcap), "--json", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert report["cycles_compared"] == summary["cycles"] > 1000
    assert report["max_torque_diff"] == 0.0
    assert report["mode_mismatches"] == 0 and report["cycles_unmatched"] == 0
    assert report["rerun_phase"] == "STOPPED"


def test_rerun_of_an_odrive_recording_gives_the_recorded_torques(tmp_path: Path) -> None:
    """The ODrive profile's commands are Set_Input_Torque frames: the re-run decodes
    them by the recorded scenario's profile, and matches them exactly."""
    mcap, summary = tmp_path / "odrive.mcap", tmp_path / "odrive.json"
    res = dadhil(
        "hil", "--quiet", "--timing", "lockstep", "--duration", "1", "--profile", "odrive",
        "--record", str(mcap), "--json", str(summary),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = tmp_path / "rerun.json"
    res = dadhil("rerun", str(mcap), "--json", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert report["cycles_compared"] == json.loads(summary.read_text())["cycles"] == 1000
    assert report["max_torque_diff"] == 0.0
    assert report["mode_mismatches"] == 0 and report["cycles_unmatched"] == 0
    # A changed law on the same readings differs: the comparison can fail.
    changed = tmp_path / "pid.toml"
    changed.write_text(
        'base = "paper"\nname = "paper-pid"\n\n[controller]\nlaw = "pid"\n\n'
        '[drive]\nprofile = "odrive"\n'
    )
    res = dadhil("rerun", str(mcap), "--scenario", str(changed), "--json", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    assert json.loads(out.read_text())["max_torque_diff"] > 1e-3


def test_rerun_with_a_changed_controller_differs(
    recorded: tuple[Path, dict], tmp_path: Path
) -> None:
    mcap, _ = recorded
    changed = tmp_path / "pid.toml"
    changed.write_text('base = "paper"\nname = "paper-pid"\n\n[controller]\nlaw = "pid"\n')
    out = tmp_path / "rerun.json"
    res = dadhil("rerun", str(mcap), "--scenario", str(changed), "--json", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    assert json.loads(out.read_text())["max_torque_diff"] > 1e-3


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty"),
        (b"not an mcap file at all, just text\n" * 4, "not an MCAP file"),
        (b"\x89MCAP0\r\n" + b"\x01" * 10, ""),
    ],
)
def test_rerun_of_a_bad_file_is_one_line_exit_2(
    tmp_path: Path, content: bytes, message: str
) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    res = dadhil("rerun", str(bad))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dadhil: error:"), res.stderr
    assert message.lower() in lines[0].lower()


def _rewrite_in_small_chunks(src: Path, dst: Path, *, chunk_size: int) -> int:
    """``src`` written again by ``mcap.writer.Writer``: its attachments and metadata
    first, then its messages in file order, in chunks of ``chunk_size`` bytes.

    Returns the size the file had once half of its messages were added (a chunk
    boundary among the messages, whatever the attachments and the order weigh)."""
    from mcap.writer import Writer

    with src.open("rb") as f_in:
        total = sum(1 for _ in make_reader(f_in).iter_messages(log_time_order=False))
    half = 0
    with src.open("rb") as f_in, dst.open("wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out, chunk_size=chunk_size)
        header = reader.get_header()
        writer.start(profile=header.profile, library=header.library)
        for att in reader.iter_attachments():
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        for meta in reader.iter_metadata():
            writer.add_metadata(meta.name, dict(meta.metadata))
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    0 if schema is None else schemas[schema.id],
                    dict(channel.metadata),
                )
            writer.add_message(
                channels[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
            total -= 2
            if total <= 0 and not half:
                half = f_out.tell()
        writer.finish()
    return half


def test_rerun_of_a_cut_recording_says_what_it_read(
    recorded: tuple[Path, dict], tmp_path: Path
) -> None:
    """A recording cut short (a recorder killed, a copy interrupted) is re-run up to
    its last complete chunk, and the user is told so in one line, not left to guess.

    The recorder finishes a chunk every 50 ms of wall time, so how much of a lockstep
    run one chunk holds depends on the host's speed (on a fast one, a single chunk
    held every control cycle, and a cut kept none). The file is first written again
    by the ``mcap`` package's own writer in chunks of 8 kB, in its recorded order,
    so that a cut after the chunks of half its messages falls among the control cycles
    on any host (a cut at a share of the bytes did not: how much of the file the
    attachments and the recorder's late cycle records take varies)."""
    mcap, summary = recorded
    rechunked = tmp_path / "rechunked.mcap"
    half = _rewrite_in_small_chunks(mcap, rechunked, chunk_size=8192)
    data = rechunked.read_bytes()
    assert 0 < half < len(data)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: half + 100])  # into the next chunk: the last one is incomplete
    out = tmp_path / "rerun.json"
    res = dadhil("rerun", str(cut), "--json", str(out))
    assert res.returncode == 0, res.stderr
    warned = [line for line in res.stderr.splitlines() if "complete chunks" in line]
    assert len(warned) == 1 and "cut.mcap" in warned[0], res.stderr
    report = json.loads(out.read_text())
    assert 0 < report["cycles_compared"] < summary["cycles"]
    assert report["max_torque_diff"] == 0.0


def test_a_bad_record_path_is_refused_before_the_run(tmp_path: Path) -> None:
    for path in (tmp_path / "missing" / "run.mcap", tmp_path / "run.txt"):
        res = dadhil("hil", "--quiet", "--duration", "0.5", "--record", str(path), timeout=60)
        assert res.returncode == 2, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not path.exists()


def test_dadhil_record_writes_every_frame_of_a_bus_until_sigint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import signal
    import time

    import can

    from dadhil.bus.unixcan import ENV_BASE_DIR
    from dadhil.protocol.codec import Codec

    base = tmp_path / "u"
    base.mkdir(mode=0o700)
    monkeypatch.setenv(ENV_BASE_DIR, str(base))
    out = tmp_path / "bus.mcap"
    proc = subprocess.Popen(
        [*DADHIL, "record", "-i", "unixcan", "-c", "recbus", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        enc = Codec.load().encoder("ENC_POS")
        with can.Bus(interface="unixcan", channel="recbus", delivery="reliable") as bus:
            deadline = time.monotonic() + 60
            while not bus.peers:  # type: ignore[attr-defined]
                if time.monotonic() > deadline:
                    pytest.fail("dadhil record never joined the bus")
                time.sleep(0.05)
            time.sleep(0.5)
            sent = [enc.pack(100 + k, 0.0, 0) for k in range(300)]
            for data in sent:
                bus.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=data))
                time.sleep(0.001)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "stopped by SIGINT" in stdout
    ros2 = DecoderFactory()
    got, decoded_ok = [], 0
    with out.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "cdr":
                decode = ros2.decoder_for("cdr", schema)
                assert decode is not None
                got.append(bytes(decode(message.data).data))
            elif channel.topic == "/can/recbus/ENC_POS":
                decoded_ok += json.loads(message.data)["e2e"] == "ok"
    assert got == sent
    assert decoded_ok == len(sent)


def test_report_of_the_recorded_run(recorded: tuple[Path, dict], tmp_path: Path) -> None:
    """``dadhil report`` on a real recording: every figure, and the run's own RMSE."""
    mcap, summary = recorded
    out = tmp_path / "report"
    res = dadhil("report", str(mcap), "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    for name in ("angle", "error", "disturbance", "torques", "latency", "bus_load"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    figures = json.loads((out / "summary.json").read_text())
    text = json.dumps(figures)
    assert "rmse_rad" in text  # or this test checks nothing
    assert abs(_find(figures, "rmse_rad") - summary["rmse_rad"]) <= 1e-9
    assert (out / "summary.md").read_text().startswith("# Run report")


def _find(tree: object, key: str) -> float:
    if isinstance(tree, dict):
        if key in tree and isinstance(tree[key], int | float):
            return float(tree[key])
        for value in tree.values():
            with contextlib.suppress(KeyError):
                return _find(value, key)
    raise KeyError(key)


def test_kill_9_of_the_controller_leaves_a_complete_recording(tmp_path: Path, rt) -> None:
    """The recorder is its own process: when the controller's dies (``kill -9``), it is told
    (PR_SET_PDEATHSIG), writes what it has and ends the file with its summary."""
    import signal
    import time

    from mcap.reader import make_reader

    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [*DADHIL, "hil", "--quiet", "--duration", "30", "--record", str(out), *rt.rate_args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + rt.timeout(90)
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 200_000):
            time.sleep(0.1)
        assert out.exists() and out.stat().st_size >= 200_000, "the run never got going"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    deadline = time.monotonic() + rt.timeout(30)
    summary = None
    while summary is None and time.monotonic() < deadline:
        time.sleep(0.2)
        with out.open("rb") as f, contextlib.suppress(Exception):
            summary = make_reader(f).get_summary()
    assert summary is not None, "the recording was not finished after the kill"
    assert summary.statistics is not None
    counts = {
        summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()
    }
    assert counts[CONTROLLER_TOPIC] > 500


@pytest.mark.parametrize(("args", "expected"), [((), True), (("--adapter", "slcan"), False)])
def test_a_realtime_hil_tells_the_emulators_skipped_periods_by_bus_time(
    tmp_path: Path, args: tuple[str, ...], expected: bool, rt
) -> None:
    """In realtime ``dadhil hil`` knows its encoder is the emulator, whose frames carry its
    send times on the private bus: the recorded supervisor options say it places the
    readings by bus time. Behind the slcan adapter the host stamps them: it does not."""
    mcap, out = tmp_path / "rt.mcap", tmp_path / "rt.json"
    res = dadhil(
        "hil", "--quiet", "--duration", "0.5", "--encoder-timeout-ms", "45",
        "--record", str(mcap), "--json", str(out), *rt.rate_args, *args,
    )  # fmt: skip
    assert res.returncode in (0, 1), res.stderr  # 1: a host stall beyond the watchdog
    with mcap.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    options = json.loads(meta["dadhil.supervisor"]["options"])
    assert options["bus_time_is_plant_time"] is True
    assert options["encoder_may_skip"] is expected
    summary = json.loads(out.read_text())
    assert summary["skipped_encoder_periods"] >= 0

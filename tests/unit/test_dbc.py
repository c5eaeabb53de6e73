"""The CAN database dbc/dadhil.dbc and the contract check of Codec.load.

The numbers here (IDs, rates) are the protocol table of docs/design.md §4.2: these tests pin
the DBC to the design, they are not a second home for the layout.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import cantools
import pytest

from dadhil.errors import ConfigError, ProtocolError
from dadhil.protocol.codec import Codec
from dadhil.protocol.dbc import default_dbc_path
from dadhil.protocol.errors import DbcContractError

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "dadhil.dbc"

CONTRACT = {
    "ESTOP": ("Source", "Reason", "Counter", "CRC"),
    "DRV1_CMD": ("Torque", "Mode", "Counter", "CRC"),
    "DRV2_CMD": ("Torque", "Mode", "Counter", "CRC"),
    "ENC_POS": ("Position", "Velocity", "Status", "Counter", "CRC"),
    "DRV1_STATUS": ("State", "Fault", "TorqueMeas", "MotorVel", "Counter", "CRC"),
    "DRV2_STATUS": ("State", "Fault", "TorqueMeas", "MotorVel", "Counter", "CRC"),
    "CTRL_HEARTBEAT": ("State", "Counter", "CRC"),
}
IDS = {
    "ESTOP": 0x010,
    "DRV1_CMD": 0x101,
    "DRV2_CMD": 0x102,
    "ENC_POS": 0x181,
    "DRV1_STATUS": 0x201,
    "DRV2_STATUS": 0x202,
    "CTRL_HEARTBEAT": 0x701,
}
CYCLE_MS = {
    "ESTOP": None,
    "DRV1_CMD": 1,
    "DRV2_CMD": 1,
    "ENC_POS": 1,
    "DRV1_STATUS": 10,
    "DRV2_STATUS": 10,
    "CTRL_HEARTBEAT": 100,
}
SENDERS = {
    "ESTOP": {"CTRL", "DRV1", "DRV2", "ENC"},
    "DRV1_CMD": {"CTRL"},
    "DRV2_CMD": {"CTRL"},
    "ENC_POS": {"ENC"},
    "DRV1_STATUS": {"DRV1"},
    "DRV2_STATUS": {"DRV2"},
    "CTRL_HEARTBEAT": {"CTRL"},
}


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(DBC, strict=True)


def test_loads_strict_with_nodes(db: Any) -> None:
    assert {node.name for node in db.nodes} == {"CTRL", "DRV1", "DRV2", "ENC"}


def test_cantools_dump_works() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DBC)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    for name in CONTRACT:
        assert f"Name:           {name}" in proc.stdout


@pytest.mark.parametrize("name", sorted(CONTRACT))
def test_message_contract(db: Any, name: str) -> None:
    msg = db.get_message_by_name(name)
    assert msg.frame_id == IDS[name]
    assert msg.length == 8
    assert not msg.is_extended_frame
    assert not msg.is_fd
    assert set(msg.senders) == SENDERS[name]
    assert msg.comment
    names = {s.name for s in msg.signals}
    assert set(CONTRACT[name]) <= names
    for sig in msg.signals:
        assert sig.byte_order == "little_endian", sig.name
        assert not sig.is_float
        assert sig.minimum is not None and sig.maximum is not None, sig.name
        assert sig.comment, f"{name}.{sig.name} has no CM_"
    counter = msg.get_signal_by_name("Counter")
    assert (counter.length, counter.is_signed) == (4, False)
    crc = msg.get_signal_by_name("CRC")
    assert (crc.start, crc.length, crc.is_signed) == (56, 8, False)  # the whole last byte


@pytest.mark.parametrize("name", sorted(CONTRACT))
def test_cycle_times_match_design(db: Any, name: str) -> None:
    assert db.get_message_by_name(name).cycle_time == CYCLE_MS[name]
    assert Codec.load(DBC).message(name).cycle_time_ms == CYCLE_MS[name]


def test_cycle_time_attribute_is_declared(db: Any) -> None:
    definitions = db.dbc.attribute_definitions
    assert "GenMsgCycleTime" in definitions
    assert definitions["GenMsgCycleTime"].kind == "BO_"
    enc = db.get_message_by_name("ENC_POS")
    assert enc.dbc.attributes["GenMsgCycleTime"].value == 1


def test_scales_units_and_ranges(db: Any) -> None:
    for name in ("DRV1_CMD", "DRV2_CMD"):
        torque = db.get_message_by_name(name).get_signal_by_name("Torque")
        assert (torque.length, torque.is_signed, torque.scale, torque.offset) == (16, True, 1e-4, 0)
        assert torque.unit == "N m"
    enc = db.get_message_by_name("ENC_POS")
    pos = enc.get_signal_by_name("Position")
    assert (pos.length, pos.is_signed, pos.scale, pos.unit) == (32, True, 1, "counts")
    assert enc.get_signal_by_name("Velocity").unit == "rad/s"
    status = db.get_message_by_name("DRV1_STATUS")
    assert status.get_signal_by_name("TorqueMeas").unit == "N m"
    assert status.get_signal_by_name("MotorVel").unit == "rad/s"


def _choices(db: Any, msg: str, sig: str) -> dict[int, str]:
    choices = db.get_message_by_name(msg).get_signal_by_name(sig).choices
    assert choices, f"{msg}.{sig} has no VAL_ table"
    return {int(k): str(v) for k, v in choices.items()}


def test_value_tables(db: Any) -> None:
    for drive in ("DRV1", "DRV2"):
        assert _choices(db, f"{drive}_CMD", "Mode") == {0: "DISABLE", 1: "TORQUE"}
        states = _choices(db, f"{drive}_STATUS", "State")
        assert {"BOOT", "IDLE", "ARMED", "FAULT"} <= set(states.values())
        faults = _choices(db, f"{drive}_STATUS", "Fault")
        assert {"TIMEOUT", "HEARTBEAT", "ESTOP", "CLAMP", "PROTOCOL", "OVERTEMP"} <= set(
            faults.values()
        )
        bits = [value for value in faults if value]
        assert all(value & (value - 1) == 0 for value in bits), "fault entries must be bits"
    assert _choices(db, "ESTOP", "Source")
    assert _choices(db, "ESTOP", "Reason")
    assert _choices(db, "CTRL_HEARTBEAT", "State")
    assert _choices(db, "ENC_POS", "Status")


def test_packaged_copy_is_the_source_of_truth() -> None:
    packaged = default_dbc_path()
    assert packaged.read_bytes() == DBC.read_bytes()
    assert Codec.load().messages.keys() == Codec.load(DBC).messages.keys()


# ---------------------------------------------------------------- broken files


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "broken.dbc"
    path.write_text(text)
    return path


def _assert_one_line(exc: pytest.ExceptionInfo[BaseException], *needles: str) -> None:
    text = str(exc.value)
    assert "\n" not in text
    for needle in needles:
        assert needle in text, text


def test_missing_message(tmp_path: Path) -> None:
    path = _write(tmp_path, DBC.read_text().replace("DRV2_CMD", "DRV2_COMMAND"))
    with pytest.raises(DbcContractError) as exc:
        Codec.load(path)
    _assert_one_line(exc, str(path), "DRV2_CMD", "missing")


def test_missing_signal(tmp_path: Path) -> None:
    lines = [
        line
        for line in DBC.read_text().splitlines()
        if not line.startswith((" SG_ Velocity :", "CM_ SG_ 385 Velocity "))
    ]
    path = _write(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(DbcContractError) as exc:
        Codec.load(path)
    _assert_one_line(exc, str(path), "ENC_POS", "Velocity")


def test_wrong_length(tmp_path: Path) -> None:
    text = (
        DBC.read_text()
        .replace("BO_ 1793 CTRL_HEARTBEAT: 8 CTRL", "BO_ 1793 CTRL_HEARTBEAT: 7 CTRL")
        .replace(
            ' SG_ Counter : 48|4@1+ (1,0) [0|15] "" DRV1,DRV2,ENC',
            ' SG_ Counter : 40|4@1+ (1,0) [0|15] "" DRV1,DRV2,ENC',
        )
        .replace(
            ' SG_ CRC : 56|8@1+ (1,0) [0|255] "" DRV1,DRV2,ENC',
            ' SG_ CRC : 48|8@1+ (1,0) [0|255] "" DRV1,DRV2,ENC',
        )
    )
    assert text.count(": 7 CTRL") == 1
    path = _write(tmp_path, text)
    with pytest.raises(DbcContractError) as exc:
        Codec.load(path)
    _assert_one_line(exc, str(path), "CTRL_HEARTBEAT", "length 7")


def test_wrong_sender(tmp_path: Path) -> None:
    path = _write(
        tmp_path, DBC.read_text().replace("BO_ 257 DRV1_CMD: 8 CTRL", "BO_ 257 DRV1_CMD: 8 ENC")
    )
    with pytest.raises(DbcContractError) as exc:
        Codec.load(path)
    _assert_one_line(exc, str(path), "DRV1_CMD", "sender")


def test_value_table_must_match_enum(tmp_path: Path) -> None:
    path = _write(tmp_path, DBC.read_text().replace('2 "ARMED"', '2 "RUNNING_"', 1))
    with pytest.raises(DbcContractError) as exc:
        Codec.load(path)
    _assert_one_line(exc, str(path), "DRV1_STATUS", "State", "DriveState")


def test_big_endian_signal_rejected(tmp_path: Path) -> None:
    text = DBC.read_text().replace(
        'SG_ Torque : 0|16@1- (0.0001,0) [-3.2768|3.2767] "N m" DRV2',
        'SG_ Torque : 7|16@0- (0.0001,0) [-3.2768|3.2767] "N m" DRV2',
    )
    with pytest.raises(DbcContractError) as exc:
        Codec.load(_write(tmp_path, text))
    _assert_one_line(exc, "DRV2_CMD", "Torque", "big-endian")


def test_several_problems_in_one_line(tmp_path: Path) -> None:
    text = DBC.read_text().replace("DRV2_CMD", "DRV2_X").replace("ENC_POS", "ENC_X")
    with pytest.raises(DbcContractError) as exc:
        Codec.load(_write(tmp_path, text))
    _assert_one_line(exc, "DRV2_CMD", "ENC_POS")


def test_unparsable_and_missing_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        Codec.load(_write(tmp_path, "this is not a DBC file\n"))
    _assert_one_line(exc, "broken.dbc", "cannot parse")
    missing = tmp_path / "absent.dbc"
    with pytest.raises(ConfigError) as exc:
        Codec.load(missing)
    _assert_one_line(exc, str(missing))


def test_strict_cantools_errors_are_config_errors(tmp_path: Path) -> None:
    # The CRC no longer fits: cantools' strict check rejects the file.
    text = DBC.read_text().replace("BO_ 385 ENC_POS: 8 ENC", "BO_ 385 ENC_POS: 7 ENC")
    with pytest.raises(ConfigError) as exc:
        Codec.load(_write(tmp_path, text))
    _assert_one_line(exc, "broken.dbc", "ENC_POS")


def test_contract_error_is_a_protocol_error() -> None:
    assert issubclass(DbcContractError, ProtocolError)

"""The controller's recorder (dadhil.node.recorder): its process, its ring, what it counts.

The sinks here write JSON lines to a file from the recorder's process; the test
reads the file once the recorder has stopped.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import can
import pytest

from dadhil.config import load_scenario
from dadhil.node.events import Phase, PhaseChange, SupervisorOptions
from dadhil.node.recorder import (
    CONTROLLER_TOPIC,
    EVENTS_TOPIC,
    LoopRecorder,
    RecorderError,
)
from dadhil.node.records import CycleLog
from dadhil.node.supervisor import Supervisor

SCENARIO = load_scenario("paper")


class FileSink:
    """Every call as one JSON line (in the recorder's process)."""

    def __init__(self, path: Path, fail_after: int | None = None) -> None:
        self.f = path.open("w")
        self.calls = 0
        self.fail_after = fail_after

    def _count(self) -> None:
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise OSError(28, "No space left on device")

    def frame(self, msg: can.Message) -> None:
        self._count()
        line = {"ts": msg.timestamp, "id": msg.arbitration_id, "data": msg.data.hex()}
        self.f.write(json.dumps({"frame": {**line, "rx": msg.is_rx}}) + "\n")

    def json(self, topic: str, schema: dict[str, Any], record: dict[str, Any], ns: int) -> None:
        self._count()
        self.f.write(json.dumps({"topic": topic, "record": record, "ns": ns}) + "\n")

    def close(self) -> None:
        self.f.close()


def lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def supervisor() -> Supervisor:
    return Supervisor(SCENARIO, SupervisorOptions(duration_s=1.0))


def frame(k: int) -> can.Message:
    return can.Message(
        timestamp=1.8e9 + k * 1e-3, arbitration_id=0x181, is_extended_id=False,
        data=bytes([k & 0xFF, 1, 2, 3, 4, 5, 6, 7]), is_rx=True,
    )  # fmt: skip


def fill(lg: CycleLog, n: int) -> None:
    for i in range(n):
        lg.k[i], lg.counts[i], lg.u[i], lg.tau1[i], lg.tau2[i] = i, 100 + i, 0.1, 0.2, -0.1
        lg.r[i], lg.rx[i], lg.sent[i], lg.done_wall[i] = 0.5, 10.0, 10.0 + 50e-6, 1.8e9 + i
        lg.n = i + 1
        lg.filled[0] = i + 1


def test_frames_cycles_and_events_reach_the_sink_in_order(tmp_path: Path) -> None:
    out = tmp_path / "rec.jsonl"
    rec = LoopRecorder(lambda: [FileSink(out)], "bench0", interval_s=0.005)
    lg = CycleLog(64)
    rec.start(lg, supervisor())
    for k in range(300):
        rec.received(frame(k))
        rec.sent(1.8e9 + k * 1e-3 + 1e-4, 0x101, bytes([k & 0xFF] * 8))
    fill(lg, 40)  # after the start: the child reads the shared log
    rec.changed([PhaseChange(0.0, Phase.RUNNING, Phase.SAFE)], "encoder timeout")
    stats = rec.stop()
    assert (stats.frames, stats.cycles, stats.events, stats.dropped_frames) == (600, 40, 1, 0)
    assert stats.error is None
    got = lines(out)
    frames = [g["frame"] for g in got if "frame" in g]
    assert [f["id"] for f in frames[:4]] == [0x181, 0x101, 0x181, 0x101]
    assert [f["rx"] for f in frames[:2]] == [True, False]
    assert frames[2]["data"] == bytes([1, 1, 2, 3, 4, 5, 6, 7]).hex()
    assert frames[0]["ts"] == 1.8e9  # the timestamp as the loop had it
    cycles = [g["record"] for g in got if g.get("topic") == CONTROLLER_TOPIC]
    assert [c["k"] for c in cycles] == list(range(40))
    assert cycles[3]["counts"] == 103 and cycles[3]["latency_us"] == pytest.approx(50.0)
    (event,) = [g["record"] for g in got if g.get("topic") == EVENTS_TOPIC]
    assert event == {"old": "RUNNING", "new": "SAFE", "cause": "encoder timeout"}
    assert rec.stop() is stats  # idempotent


def test_a_recorder_a_whole_ring_behind_counts_what_it_lost(tmp_path: Path) -> None:
    out = tmp_path / "rec.jsonl"
    rec = LoopRecorder(lambda: [FileSink(out)], "bench0", queue_size=256, interval_s=30.0)
    rec.start(CycleLog(8), supervisor())
    for k in range(5000):  # the child sleeps through all of it
        rec.received(frame(k))
    stats = rec.stop()
    assert stats.dropped_frames > 4000  # or this test checks nothing
    assert stats.frames + stats.dropped_frames == 5000
    kept = [g["frame"]["ts"] for g in lines(out)]
    assert kept == sorted(kept) and kept[-1] == frame(4999).timestamp  # the newest are kept


def test_a_sink_that_cannot_start_is_an_error_before_the_run(tmp_path: Path) -> None:
    def broken() -> list[FileSink]:
        raise OSError(13, "Permission denied", str(tmp_path / "x.mcap"))

    rec = LoopRecorder(broken, "bench0")
    with pytest.raises(RecorderError, match="Permission denied"):
        rec.start(CycleLog(8), supervisor())


def test_a_sink_that_fails_during_the_run_is_reported_and_the_loop_goes_on(
    tmp_path: Path,
) -> None:
    out = tmp_path / "rec.jsonl"
    rec = LoopRecorder(lambda: [FileSink(out, fail_after=10)], "bench0", interval_s=0.005)
    rec.start(CycleLog(8), supervisor())
    for k in range(100):
        rec.received(frame(k))  # never raises, whatever the child does
    stats = rec.stop()
    assert stats.error is not None and "No space left" in stats.error
    assert stats.frames < 100

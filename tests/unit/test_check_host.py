"""``dadhil check --host`` (dadhil.app.check_host): the advice rules by hand-fed figures, the
command line's errors, and one short real run for the JSON's shape (its values are the host's)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dadhil.app.check_host import (
    HOST_RATES_HZ,
    HostFacts,
    WakeStats,
    advise,
    cpu_stat,
    judge_rates,
    steal_share,
)
from dadhil.app.hostcal import CycleCost
from dadhil.bus.realtime import Scheduling

FIFO = Scheduling("SCHED_FIFO", 45, True, (0, 1))
OTHER = Scheduling("SCHED_OTHER", 0, False, (0, 1))


def cost(p50: float, p99: float | None = None) -> CycleCost:
    return CycleCost(p50, 2 * p50 if p99 is None else p99, p50, 1000)


def facts(**changes) -> HostFacts:
    base = {
        "kernel": "6.1.0",
        "preemption": "PREEMPT_DYNAMIC",
        "preempt_rt": False,
        "governors": {"0": "performance", "1": "performance"},
        "isolated": "",
        "rt_throttle": "95 %",
        "steal_share": 0.0,
        "cpus": 4,
    }
    return HostFacts(**{**base, **changes})


def wake(p99_us: float = 50.0, late: int = 0, max_us: float = 80.0) -> WakeStats:
    return WakeStats(1000.0, 3000, 20.0, p99_us, max_us, late, 100.0)


def test_wake_stats_count_the_late_wake_ups_by_a_tenth_of_the_period():
    late = np.full(1000, 20e-6)
    late[:3] = [150e-6, 101e-6, 2e-3]  # three beyond 100 us at 1 kHz
    stats = WakeStats.of(late, 1000.0)
    assert (stats.samples, stats.late, stats.late_threshold_us) == (1000, 3, pytest.approx(100))
    assert stats.p50_us == pytest.approx(20) and stats.max_us == pytest.approx(2000)
    assert WakeStats.of(late, 2000.0).late_threshold_us == pytest.approx(50)
    with pytest.raises(ValueError, match="no wake-ups"):
        WakeStats.of(np.array([]), 1000.0)


def test_steal_from_proc_stat():
    before = cpu_stat("cpu  100 0 50 800 10 0 0 40 0 0\ncpu0 1 2 3\n")
    after = cpu_stat("cpu  200 0 100 1500 10 0 0 140 7 0\n")
    assert before == (40, 1000) and after == (140, 1950)  # guest time is in user already
    assert steal_share(before, after) == pytest.approx(100 / 950)
    assert steal_share(after, after) is None
    with pytest.raises(ValueError, match="no cpu line"):
        cpu_stat("intr 1 2 3")


def test_rates_by_hostcals_rule_2_khz_first():
    rates = judge_rates(cost(60), cost(40), wake_p99_us=80)  # 60 us <= 20 % of 500 us
    assert [r.rate_hz for r in rates] == list(HOST_RATES_HZ)
    assert all(r.held for r in rates)
    slow = judge_rates(cost(150, 300), cost(40), wake_p99_us=80)
    assert [r.held for r in slow] == [False, True, True, True]
    assert slow[0].reasons == ("emulator cycle p50 150 us > 20% of 500 us",)


def test_a_good_host_needs_nothing():
    rates = judge_rates(cost(60), cost(40), 80)
    assert advise(1000.0, FIFO, wake(), rates, facts(), 1.0) == ()


def test_refused_fifo_governor_and_steal_are_always_said():
    rates = judge_rates(cost(60), cost(40), 80)
    host = facts(governors={"0": "powersave", "1": "performance"}, steal_share=0.05)
    lines = advise(1000.0, OTHER, wake(), rates, host, 1.0)
    assert len(lines) == 3
    assert lines[0].startswith("SCHED_FIFO was refused: to permit it: `ulimit -r 45")
    assert lines[1].startswith("CPU frequency governor powersave on CPU 0: set performance")
    assert lines[2].startswith("the hypervisor took 5.0 % of this machine's CPU time")
    unlocked = advise(1000.0, Scheduling("SCHED_FIFO", 45, False, (0,)), wake(), rates, facts(), 1)
    assert unlocked == (unlocked[0],) and "ulimit -l unlimited" in unlocked[0]


def test_late_wake_ups_ask_for_an_isolated_cpu_and_a_preempt_rt_kernel():
    rates = judge_rates(cost(60, 100), cost(40, 100), wake_p99_us=800)  # 1 kHz: 900 > 750
    assert not next(r for r in rates if r.rate_hz == 1000.0).held
    lines = advise(1000.0, FIFO, wake(p99_us=800, late=40, max_us=3000), rates, facts(), 1.0)
    assert lines[0].startswith("no isolated CPU: boot with `isolcpus=3 nohz_full=3 rcu_nocbs=3`")
    assert lines[1].startswith("a PREEMPT_RT kernel bounds the wake-up latency (max 3000 us")
    # Already isolated, already PREEMPT_RT: neither is asked for again.
    done = facts(isolated="3", preempt_rt=True)
    assert advise(1000.0, FIFO, wake(800, 40, 3000), rates, done, 1.0) == ()


def test_slow_cycles_ask_for_a_faster_cpu_or_the_rate_held():
    rates = judge_rates(cost(300, 500), cost(100), wake_p99_us=80)  # 1 kHz: 300 > 200
    lines = advise(1000.0, FIFO, wake(), rates, facts(isolated="1", preempt_rt=True), 6.0)
    assert lines == (
        "the nodes' own cycles are the limit at 1000 Hz (host factor 6.0x, 1.0 on a fast "
        "host): a faster CPU, or --rate 500 (held here)",
    )


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--seconds", "0"], "--seconds: 0: out of range, allowed (0, 600]"),
        (["--seconds", "nan"], "--seconds: 'nan': must be a finite number"),
        (["--jog"], "--host checks this computer, on no bus: not with --jog"),
        (["-i", "virtual", "-c", "x"], "not with -i, -c"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(extra, needle):
    done = subprocess.run(
        [sys.executable, "-m", "dadhil", "check", "--host", *extra],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.splitlines()) == 1 and needle in done.stderr, done.stderr


def test_seconds_goes_with_host():
    done = subprocess.run(
        [sys.executable, "-m", "dadhil", "check", "--seconds", "2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert done.stderr.strip() == "dadhil: error: --seconds goes with --host"


def test_a_short_real_run_prints_one_table_and_keeps_every_figure(tmp_path):
    out = tmp_path / "host.json"
    done = subprocess.run(
        [sys.executable, "-m", "dadhil", "check", "--host", "--rate", "500", "--seconds", "0.4",
         "--json", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    report = json.loads(out.read_text())
    assert done.returncode == (0 if report["held"] else 1), done.stderr
    assert "dadhil check --host: 200 wake-ups at 500 Hz" in done.stdout
    assert f"500 Hz: {'held' if report['held'] else 'NOT held'} with margin" in done.stdout
    assert list(report) == [
        "rate_hz", "seconds", "host_factor", "scheduling", "warnings", "wake", "emulator",
        "controller", "facts", "rates", "advice", "held",
    ]  # fmt: skip
    assert report["wake"]["samples"] == 200 and report["wake"]["rate_hz"] == 500
    assert 0 <= report["wake"]["p50_us"] <= report["wake"]["p99_us"] <= report["wake"]["max_us"]
    assert [r["rate_hz"] for r in report["rates"]] == list(HOST_RATES_HZ)
    held_500 = next(r["held"] for r in report["rates"] if r["rate_hz"] == 500)
    assert held_500 == report["held"]
    for node in ("emulator", "controller"):
        assert report[node]["cycles"] == 1000 and report[node]["cpu_p50_us"] > 0
    assert set(report["scheduling"]) == {"policy", "priority", "memory_locked", "cpus"}
    assert report["facts"]["cpus"] >= 1 and isinstance(report["facts"]["preempt_rt"], bool)

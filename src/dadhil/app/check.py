"""``dadhil check``: the preflight a person runs before the first closed-loop run on a rig.

What it is for
    A new rig (or the emulator playing a faulty one) is checked in two parts,
    each item judged PASS / WARN / FAIL with one line that says what to fix:

    * **passive** (always; sends nothing at all): listen ``--listen-s`` seconds
      and report which nodes were heard, each message's rate against its DBC
      cycle time, the E2E health (rejections by reason, the codec's
      :class:`~dadhil.protocol.codec.Receiver`), the drives' states and fault
      bits, the encoder's mean angle and noise, the bus load, and whether
      another controller is on the bus (a FAIL: two controllers must never
      command the same drives);
    * **jog** (``--jog --torque-limit NM --envelope-rad RAD``): act as the
      controller for a few seconds, as ``dadhil.node.supervisor`` does
      (heartbeats, INIT then READY arming, RUNNING releases the emulator's
      brake), and measure the drive signs, the backlash gap and the preload.

    ``--host`` checks this computer instead, on no bus (:mod:`dadhil.app.check_host`):
    wake-up latency with a run's real-time settings, the nodes' CPU per cycle,
    the loop rates held with margin and what to change.

Drive profiles (``--profile``, default the scenario's ``[drive] profile``; docs/design.md §4.7)
    ``dadhil``: the drives are DRV1 / DRV2 of the DBC (DRVn_CMD, DRVn_STATUS,
    E2E). ``odrive``: two ODrive axes speaking CAN Simple 0.6 at
    ``drive.odrive_node1`` / ``odrive_node2`` (:mod:`dadhil.protocol.odrive`);
    the load encoder stays the DBC's ENC_POS node (E2E protected) in both, and
    the CTRL_HEARTBEAT and ESTOP are the DBC's in both. For ``odrive`` the
    passive part reports each axis's Heartbeat rate against the firmware
    default (:data:`~dadhil.protocol.odrive.HEARTBEAT_CYCLE_S`), whether its
    encoder estimates are heard (informative: the jog reads ENC_POS; with a
    motor-side ``drive.angle_source`` they must come every loop period), its
    state (IDLE is ready; CLOSED_LOOP_CONTROL with no controller of ours or a
    latched axis error is a FAIL naming the :class:`~dadhil.protocol.odrive.AxisError`
    flags and the operator's Clear_Errors), and any Set_Input_Torque,
    Set_Axis_State or Set_Controller_Mode frame for our nodes as another
    controller; the E2E item covers the DBC's frames only. The jog is the same
    procedure: :class:`_Jog` speaks torques and reads a DriveState per drive,
    and the controller node's :class:`~dadhil.node.drives.DriveLink` of the
    profile puts them on the bus as the supervisor does (ODrive: Set_Input_Torque
    to both nodes every cycle, which feeds the axes' watchdog; a drive that gets a
    torque is armed with Set_Controller_Mode TORQUE_CONTROL / PASSTHROUGH then
    Set_Axis_State CLOSED_LOOP_CONTROL, a disabled one is asked IDLE, each asked
    again with the heartbeat until its Heartbeat reports it). The end of the jog
    asks IDLE of both until the Heartbeats say so (at most 3 Heartbeat periods),
    then sends the DBC's ESTOP and each axis's Estop if one is still in
    CLOSED_LOOP_CONTROL (that latches ESTOP_REQUESTED: the operator clears it).

Jog procedure (docs/design.md §2 for the plant, §4 for the protocol)
    The pendulum is unstable under gravity (inverted) and the drives are
    torque sources, so nothing stands still on its own once the brake lets go.
    Every step watches the load encoder: an angle more than ``--envelope-rad``
    from the start angle stops the jog at once (both drives DISABLE, then
    ESTOP if a drive still says ARMED), and so does a drive FAULT or Ctrl-C.

    1. *Sign of drive 1*: drive 2 DISABLEd, drive 1 ramps to +``jog`` (the
       torque limit) in 30 ms and holds it until the load has moved a fifth of the
       envelope (or 0.6 s). The jog torque is required to be at least twice the
       gravity torque at the envelope's edge (checked before anything is sent),
       so the direction of travel is the drive's sign and not gravity's.
    2. *Hold*: drive 1 alone, with the sign just measured, holds the start
       angle with a PD law (natural frequency 15 rad/s on the scenario's
       inertia). Gravity presses its mesh to one side, so the hold does not
       cross the gap.
    3. *Sign of drive 2*: while drive 1 holds, drive 2 pushes +``jog``/2 for
       0.3 s; the hold gives way by ``N tau / Kp``, positive for a drive that
       pushes the load positive. Drive 2 must push it negative (mirrored).
    4. *Gap* (both signs right), three times, median: from a dual-drive hold
       (step 5's allocation at the bias), drive 2 is DISABLEd and drive 1 steps
       to -``jog``. Its rotor leaves its positive flank, crosses the whole gap
       2 alpha in free flight (relative acceleration a_r = N tau / J_m'), hits
       the negative flank and drags the load along. The load encoder sees free
       fall under gravity (plus the hold's residual motion, a line fitted to its
       last 30 ms) until the hit and the pair accelerating after it; the flight
       time t_f is fitted to the measured excess over that (a one-parameter
       least-squares fit of :func:`excess_model`, with the hit's restitution
       from the mesh stiffness and damping), and alpha = a_r t_f^2 / 4. It uses
       the scenario's rotor and load inertias: it measures alpha J_m', not alpha.
       The step ends 10 mrad beyond free fall, well inside the envelope.
    5. *Preload* (a proxy): under a dual-drive hold (tau_1 = b + max(u, 0),
       tau_2 = b + max(-u, 0), as the controller allocates), the preload b is
       halved from ``controller.bias_nm`` down to bias/8, and the smallest b
       at which the load stays still (encoder std below 3 counts over the last
       0.3 s of 0.8 s: no chatter across the gap) is reported. The configured
       bias must hold; the smallest holding preload is what the rig needs at
       rest, not under the run's accelerations (the emulator holds at any b > 0).

    The drives are DISABLEd (ODrive: IDLE) at the end, also on Ctrl-C and on any
    error. "DISABLE" above is IDLE for an ODrive axis, and a drive's FAULT an
    axis error.

Accuracy (the emulator, ``paper``, 0.05 N m, envelope 0.2 rad, 2-core VM)
    Signs: travel of +40 to +45 mrad (drive 1) and -24 to -31 mrad (drive 2),
    against a threshold of 1 % of the envelope, with either profile. Gap (the
    median of three steps; 5 native and 6 ODrive runs, load average 2-4): -12 %
    to +28 % on a correct rig, +80 % to +98 % with twice the configured gap (3
    runs), hence :data:`GAP_TOLERANCE` = 50 %. The jog takes about 6 s.

Structure
    The judgements are pure functions (numbers in, :class:`Item` verdicts out,
    ``tests/unit/test_check.py``), and so are the passive :class:`Tally` and
    the drive links (frames in, frames and states out); :class:`BusSession`,
    :func:`listen` and :func:`run_jog` are the shell that owns the bus and the
    clock.

Limits
    The two drive profiles above (the packaged DBC or ``--dbc`` for the
    encoder and the native drives; CAN Simple 0.6 for ODrives, standard IDs,
    the node IDs of the scenario); one encoder, two drives; the gap estimate
    assumes torque-source drives (their command delay and current-loop lag
    from the scenario) and an inelastic hit. ODrive: the axes must be
    calibrated and IDLE at start (the check runs no calibration or startup
    sequence, and never sends Clear_Errors); the jog does not use their
    encoder estimates. Drive 2 is asked IDLE and CLOSED_LOOP_CONTROL again
    around every gap step; a real axis enters closed loop some milliseconds
    after the request, which the holds before drive 2 pushes (0.15 s) and
    before each step (0.8 s) cover; the jog waits for drive 1's Heartbeat to
    report it. Against the emulator, run it with ``--release running``: with
    its odrive default (``armed``) the brake only lets go once both axes are
    armed, and the sign of drive 1 (drive 2 disabled) reads no motion.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dadhil.app.check_jog import BusSession, check_jog_limits, drive_link, judge_jog, run_jog
from dadhil.app.check_passive import (
    DEFAULT_BITRATE,
    CheckError,
    check_profile,
    judge_passive,
    listen,
    odrive_nodes,
)
from dadhil.app.cmdline import command_main, with_rig_bus
from dadhil.app.verdict import Verdict, overall, render, to_json
from dadhil.bus.realtime import apply_realtime
from dadhil.bus.shell import open_bus
from dadhil.config import Scenario, load_scenario
from dadhil.errors import ConfigError
from dadhil.options import EXIT_FAULT, EXIT_OK, add_bus_arguments, bus_kwargs, number
from dadhil.protocol.codec import Codec

log = logging.getLogger("dadhil.check")

HOST_SECONDS = 3.0
"""``--host``'s wake-up test, seconds, unless ``--seconds`` says otherwise."""


def cmd_check(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario).with_rate_option(args.rate)
    if args.host:
        return _check_host(args, scenario)
    if args.seconds is not None:
        raise CheckError("--seconds goes with --host")
    if args.profile is not None:
        scenario = scenario.with_drive(profile=args.profile)
    limits = None
    if args.jog:
        limits = check_jog_limits(scenario, args.torque_limit, args.envelope_rad)
    elif args.torque_limit is not None or args.envelope_rad is not None:
        raise CheckError("--torque-limit and --envelope-rad go with --jog")
    codec = Codec.load(args.dbc)
    check_profile(scenario, codec)
    args = with_rig_bus(args, scenario.bus)  # a rig file's [bus]: what the command line leaves out
    bitrate = int(args.bitrate or DEFAULT_BITRATE)
    bus = open_bus(args.interface, args.channel, args.bitrate, **bus_kwargs(args.bus_kwargs))
    profile = scenario.drive.profile
    extra: dict[str, Any] = {"scenario": scenario.name, "profile": profile, "bitrate": bitrate}
    if profile == "odrive":
        extra["odrive_nodes"] = list(odrive_nodes(scenario.drive))
    # The cansend line of the advice names a SocketCAN interface: this one, or a placeholder.
    channel = str(args.channel) if args.interface == "socketcan" and args.channel else "can0"
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        obs = listen(bus, codec, scenario, args.listen_s, bitrate)
        items = judge_passive(obs, codec, scenario, channel)
        extra["passive"] = dataclasses.asdict(obs) | {"encoder_counts": len(obs.encoder_counts)}
        if limits is not None:
            session = BusSession(bus, codec, scenario, drive_link(scenario.drive, codec))

            def on_signal(signum: int, _frame: Any) -> None:
                session.stop_reason = f"stopped by {signal.Signals(signum).name}"

            signal.signal(signal.SIGINT, on_signal)
            signal.signal(signal.SIGTERM, on_signal)
            # The jog commands the drives as the controller does: with a run's real-time
            # settings (the emulator has them too), given back at its end.
            granted = apply_realtime(None, None)
            for warning in granted.warnings:
                log.warning("warning: %s", warning)
            try:
                result = run_jog(session, scenario, limits)
            finally:
                granted.restore()
            items += judge_jog(result, scenario, limits)
            extra["jog"] = dataclasses.asdict(result) | {
                "torque_limit_nm": limits.torque_nm,
                "envelope_rad": limits.envelope_rad,
                "preload_holds": {f"{k:g}": v for k, v in result.preload_holds.items()},
                "scheduling": granted.scheduling.to_dict(),
            }
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bus.shutdown()
    verdict = overall(items)
    render(items, verdict)
    if args.json is not None:
        try:
            args.json.write_text(
                json.dumps(to_json(items, verdict, extra), indent=2, default=str) + "\n"
            )
        except OSError as exc:
            raise ConfigError(f"cannot write {args.json}: {exc.strerror}") from None
    return EXIT_OK if verdict is Verdict.PASS else EXIT_FAULT


def _check_host(args: argparse.Namespace, scenario: Scenario) -> int:
    from dadhil.app.check_host import run_host_check

    given = [
        option
        for option, value in (
            ("--jog", args.jog),
            ("--torque-limit", args.torque_limit),
            ("--envelope-rad", args.envelope_rad),
            ("-i", args.interface),
            ("-c", args.channel),
        )
        if value not in (None, False)
    ]
    if given:
        raise CheckError(f"--host checks this computer, on no bus: not with {', '.join(given)}")
    if args.seconds is None:
        args = argparse.Namespace(**{**vars(args), "seconds": HOST_SECONDS})
    return run_host_check(args, scenario)


def add_check_command(subparsers: argparse._SubParsersAction) -> None:
    """``dadhil check``: the preflight before the first closed-loop run on a rig."""
    p = subparsers.add_parser(
        "check",
        help="preflight a rig: nodes, rates, E2E, drive states; --jog: signs, gap, preload",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    add_bus_arguments(p)
    p.add_argument("--scenario", default="paper", help="packaged scenario name or TOML file")
    p.add_argument(
        "--dbc",
        help="CAN database of the encoder, heartbeat and ESTOP, and of the drives with "
        "--profile dadhil (default: the packaged dadhil.dbc)",
    )
    p.add_argument(
        "--profile",
        choices=("dadhil", "odrive"),
        help="the drives' protocol: dadhil (our DBC, E2E) or odrive (CAN Simple 0.6 at the "
        "scenario's drive.odrive_node1/2); default: the scenario's [drive] profile",
    )
    p.add_argument(
        "--rate",
        type=number(0, lo_open=True),
        metavar="HZ",
        help="the rig's loop rate, Hz: the encoder's rate and the jog's (default: the scenario's)",
    )
    p.add_argument(
        "--listen-s",
        type=number(0.1, 60),
        default=2.0,
        metavar="S",
        help="passive listen time (default 2)",
    )
    p.add_argument("--json", type=Path, metavar="OUT.json", help="write every figure here")
    host = p.add_argument_group("host (this computer, no bus)")
    host.add_argument(
        "--host",
        action="store_true",
        help="measure this computer as cyclictest would (wake-up latency with a run's "
        "real-time settings, the nodes' CPU per cycle) and say which loop rates it holds "
        "and what to change; exit 1 when --rate is not held",
    )
    host.add_argument(
        "--seconds",
        type=number(0, 600, lo_open=True),
        metavar="S",
        help=f"--host: how long the wake-ups are measured (default {HOST_SECONDS:g})",
    )
    jog = p.add_argument_group("jog (sends commands: the rig moves)")
    jog.add_argument(
        "--jog", action="store_true", help="act as the controller: signs, backlash gap, preload"
    )
    jog.add_argument(
        "--torque-limit",
        type=number(0, lo_open=True),
        metavar="NM",
        help="largest drive torque of the jog (motor side), at most the scenario's drive limit",
    )
    jog.add_argument(
        "--envelope-rad",
        type=number(0, lo_open=True),
        metavar="RAD",
        help="stop at once when the load leaves this band around its start angle",
    )
    p.set_defaults(func=cmd_check)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dadhil.app.check ...``: ``dadhil check ...``, as the CLI runs it."""
    return command_main("check", add_check_command, argv)


if __name__ == "__main__":
    sys.exit(main())

"""The controller node's vocabulary: phases, SAFE causes, its rules, what it outputs.

:class:`Phase` and :class:`SafeCause` name the node's states and why it went SAFE
(docs/design.md §4.4); :class:`SupervisorOptions` are its timing rules (§4.5);
:class:`Output` is what one event asks the shell to send (commands first, then other
frames), with the RUNNING cycle's :class:`CycleRecord` and the :class:`PhaseChange`
list. Data only: the supervisor (:mod:`dadhil.node.supervisor`) makes them, the loop,
the recorder and ``dadhil rerun`` read them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import NamedTuple

from dadhil.protocol.frame import Frame
from dadhil.protocol.values import ControllerState


class Phase(enum.Enum):
    INIT = "INIT"
    READY = "READY"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    STOPPED = "STOPPED"
    SAFE = "SAFE"


HEARTBEAT_STATE = {
    Phase.INIT: ControllerState.INIT,
    Phase.READY: ControllerState.READY,
    Phase.RUNNING: ControllerState.RUNNING,
    Phase.STOPPING: ControllerState.STOPPING,
    Phase.STOPPED: ControllerState.STOPPING,
    Phase.SAFE: ControllerState.FAULT,
}
"""CTRL_HEARTBEAT State of each phase (the DBC has no STOPPED: it is the end of STOPPING)."""


class SafeCause(enum.Enum):
    """Why the node entered SAFE."""

    SIGNAL = "signal"  # SIGINT or SIGTERM
    ENCODER_TIMEOUT = "encoder_timeout"
    DRIVE_FAULT = "drive_fault"
    E2E_BURST = "e2e_burst"
    ESTOP = "estop"  # another node raised one
    START_TIMEOUT = "start_timeout"  # no ENC_POS at all
    ARM_TIMEOUT = "arm_timeout"
    PEER_EXIT = "peer_exit"  # the emulator process died before its first frame
    BUS_ERROR = "bus_error"  # a send failed
    INTERNAL_ERROR = "internal_error"  # an exception inside a cycle (a bug): never armed on
    # The sensor and envelope rules of dadhil.node.limits (ESTOP reason LIMIT):
    ENCODER_JUMP = "encoder_jump"
    INNOVATION = "innovation"
    ENCODER_STUCK = "encoder_stuck"
    ENVELOPE = "envelope"
    TRACKING_ERROR = "tracking_error"


@dataclass(frozen=True)
class Safe:
    """The SAFE entry: its cause, a one-line detail for a person, and when (shell clock)."""

    cause: SafeCause
    detail: str
    t: float

    def __str__(self) -> str:
        return self.detail


@dataclass(frozen=True)
class SupervisorOptions:
    """The node's timing rules (docs/design.md §4.5); times in seconds."""

    duration_s: float  # run time in RUNNING (reference time)
    ramp_s: float = 0.2  # preload ramp while the brake holds
    settle_s: float = 0.1  # hold after the ramp
    encoder_timeout_periods: float = 3.0
    start_timeout_s: float = 10.0  # the first ENC_POS must come within this
    arm_timeout_s: float = 10.0  # drives ARMED this long after the first ENC_POS
    safe_window_s: float = 0.05  # drives must confirm the disarm within this
    heartbeat_period_s: float = 0.1
    stop_cycles: int = 3  # DISABLE cycles of STOPPING
    bus_time_is_plant_time: bool = True  # realtime: frames' bus times follow the plant's clock
    # The encoder may skip periods, its counter stepping by one, and its frames carry
    # its own send times (our emulator on unixcan, on a host that stalls it): RUNNING
    # readings are then placed in their periods by bus time (docs/design.md §3.10).
    # Never for a real encoder: a USB adapter's host-side stamps jitter by periods.
    encoder_may_skip: bool = False


class PhaseChange(NamedTuple):
    t: float
    old: Phase
    new: Phase


class CycleRecord(NamedTuple):
    """What one RUNNING control cycle computed (the shell adds its times)."""

    k: int  # cycle index since RUNNING: reference time k T
    counts: int  # the reading used, or NO_READING
    u: float
    tau1: float
    tau2: float
    disturbance: float
    r: float  # the reference r(k T)
    theta_hat: float  # the controller's estimates after this reading
    speed: float


class Output(NamedTuple):
    """What to send now, in order: ``commands`` (DRV1_CMD, DRV2_CMD) first, then ``frames``.

    ``cycle`` is set when a RUNNING control cycle ran; ``changes`` lists the
    phase changes this event caused.
    """

    commands: tuple[Frame, Frame] | None = None
    frames: tuple[Frame, ...] = ()
    cycle: CycleRecord | None = None
    changes: tuple[PhaseChange, ...] = ()


NOTHING = Output()

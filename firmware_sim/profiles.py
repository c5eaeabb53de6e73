"""The emulator's drive profiles and releases: their names, defaults and what each refuses.

What it is for
    A rig (:class:`firmware_sim.rig.Rig`) is built with a drive profile (what
    the two drives speak: ``dadhil``, the DBC's DRV1 / DRV2, or ``odrive``, two
    ODrive axes speaking CAN Simple 0.6 at two node IDs) and a release (when
    the start fixture's brake lets go: ``running``, ``armed``, ``start``).
    The command line (:mod:`firmware_sim.__main__`) offers these choices and
    refuses a bad combination with :func:`check_profile` before it opens a
    bus; the rig checks again, so no caller builds one that cannot run.
    What each profile and release does is docs/design.md §4.7 and §5, and
    :class:`~firmware_sim.rig.Rig`'s docstring for the emulator's side.

Limits
    Pure checks of names and numbers: no bus, no clock. Whether a node ID
    clashes with the DBC is known only when a codec is given.
"""

from __future__ import annotations

from dadhil.config import FaultConfig
from dadhil.errors import ConfigError
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec

__all__ = [
    "DEFAULT_ODRIVE_NODES",
    "PROFILES",
    "RELEASE_MODES",
    "check_profile",
    "default_release",
]

RELEASE_MODES = ("running", "armed", "start")
"""When the brake lets go: the RUNNING heartbeat, the first armed drive, or t = 0."""
PROFILES = ("dadhil", "odrive")
"""What the two drives speak: the dadhil DBC, or ODrive CAN Simple 0.6."""
DEFAULT_ODRIVE_NODES = (1, 2)
"""CAN Simple node IDs of drive 1 and drive 2 with ``profile="odrive"``."""


def default_release(profile: str) -> str:
    """The release of a profile: the RUNNING heartbeat (dadhil), both axes armed (odrive)."""
    return "armed" if profile == "odrive" else "running"


def check_profile(
    profile: str,
    *,
    release: str,
    odrive_nodes: tuple[int, ...] = DEFAULT_ODRIVE_NODES,
    faults: tuple[FaultConfig, ...] = (),
    codec: Codec | None = None,
) -> None:
    """Refuse what a drive profile cannot do, with one line naming the option.

    Raises:
        ConfigError: an unknown profile; with ``odrive``: not two distinct node
            IDs 0..63, a node whose 32 IDs hold a message of ``codec``'s DBC, a
            ``drive_fault`` or a frame fault on a message other than ENC_POS.
    """
    if profile not in PROFILES:
        raise ConfigError(f"profile {profile!r}: expected one of {', '.join(PROFILES)}")
    if profile != "odrive":
        return
    nodes = tuple(odrive_nodes)
    if len(nodes) != 2 or nodes[0] == nodes[1]:
        raise ConfigError(f"--odrive-nodes {nodes!r}: expected two distinct node IDs")
    for node in nodes:
        if not 0 <= node <= od.MAX_NODE_ID:
            raise ConfigError(f"--odrive-nodes: node {node} out of range 0..{od.MAX_NODE_ID}")
        if codec is None:
            continue
        if clash := codec.id_clash(*od.node_ids(node)):
            raise ConfigError(f"--odrive-nodes: node {node}: its {clash}")
    for fault in faults:
        if fault.kind == "drive_fault":
            raise ConfigError(
                "fault drive_fault: the odrive profile has no dadhil drive firmware to inject into"
            )
        if fault.message and fault.message != "ENC_POS":
            raise ConfigError(
                f"fault {fault.kind} on {fault.message}: with the odrive profile the emulator "
                "sends and receives no DBC message but ENC_POS"
            )

"""The one exception hierarchy of dadhil.

Every error a user can cause (a bad scenario file, a malformed frame, a design
that has no solution, a bus that cannot be opened) is a subclass of
:class:`DadhilError`, so the command line can print it as one line and exit
non-zero, and callers can catch exactly the family they can handle.
"""


class DadhilError(Exception):
    """Root of every error raised on purpose by dadhil."""


class ConfigError(DadhilError):
    """A scenario or configuration file is invalid (names the file and the key)."""


class DesignError(DadhilError):
    """A controller or observer design has no solution (names the reason)."""


class ProtocolError(DadhilError):
    """A CAN frame or the CAN database violates the protocol."""


class BusError(DadhilError):
    """A CAN bus cannot be opened or used."""

"""The one exception hierarchy of dadhil.

Every error a user can cause (a bad scenario file, a malformed frame, a design
that has no solution, a bus that cannot be opened) is a subclass of
:class:`DadhilError`, so the command line can print it as one line and exit
non-zero, and callers can catch exactly the family they can handle.
"""

from __future__ import annotations


class DadhilError(Exception):
    """Root of every error raised on purpose by dadhil."""


class ConfigError(DadhilError):
    """A scenario or configuration file is invalid (names the file and the key).

    Raised for one key, it carries ``key`` (``"loop.rate_hz"``), ``value`` and
    ``reason`` as fields, and ``source`` once the file is known, so a caller that
    set the key from a command-line option can name the option instead
    (:meth:`as_option`). Raised with a message only, it is that message.
    """

    def __init__(
        self,
        message: str,
        *,
        key: str | None = None,
        value: object = None,
        source: str | None = None,
    ) -> None:
        super().__init__(message)
        self.reason = message
        self.key = key
        self.value = value
        self.source = source

    def __str__(self) -> str:
        if self.key is None:
            return self.reason
        where = f"{self.source}: " if self.source else ""
        return f"{where}{self.key} = {self.value!r}: {self.reason}"

    def at(self, source: str) -> ConfigError:
        """The same error, located in ``source`` (a file or ``scenario:NAME``)."""
        if self.key is None:
            return ConfigError(f"{source}: {self.reason}")
        return ConfigError(self.reason, key=self.key, value=self.value, source=source)

    def as_option(self, option: str) -> ConfigError:
        """The same error, told as the command-line ``option`` that set the key."""
        return ConfigError(f"{option} {self.value!r}: {self.reason}")


class DesignError(DadhilError):
    """A controller or observer design has no solution (names the reason)."""


class ProtocolError(DadhilError):
    """A CAN frame or the CAN database violates the protocol."""


class BusError(DadhilError):
    """A CAN bus cannot be opened or used."""

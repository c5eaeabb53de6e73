"""CRC-8 SAE J1850 and the dadhil end-to-end (E2E) checksum.

The bus protects every frame in the style of AUTOSAR E2E profile 1 with
CRC-8 SAE J1850: polynomial 0x1D, initial value 0xFF, final XOR 0xFF, neither
input nor output reflected (check value ``crc8_sae_j1850(b"123456789") ==
0x4B``). The E2E checksum of a frame runs over its *data ID* (the frame ID as
two bytes, little-endian) followed by every payload byte except the CRC byte.

This module is the readable reference: a 256-entry table built at import and a
byte loop. The generated fast path (:mod:`dadhil.protocol.codegen`) uses the same table
with the loop unrolled per message, and the two derived tables below; tests pin both to
each other and to the known check value. Pure functions, no state; ``data`` is any
bytes-like object.
"""

from __future__ import annotations

from collections.abc import Iterable

POLY = 0x1D
"""Generator polynomial x^8 + x^4 + x^3 + x^2 + 1 (the x^8 term implied)."""
INIT = 0xFF
"""Register value before the first byte."""
XOR_OUT = 0xFF
"""XORed into the register after the last byte."""
CHECK = 0x4B
"""CRC of the ASCII bytes ``b"123456789"`` (the catalogue check value)."""


def _build_table(poly: int) -> tuple[int, ...]:
    """Return the 256-entry table of the MSB-first CRC-8 with ``poly``."""
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


TABLE: tuple[int, ...] = _build_table(POLY)
"""``TABLE[r ^ b]`` is the register after feeding byte ``b`` into register ``r``."""

TABLE_FINAL: tuple[int, ...] = tuple(value ^ XOR_OUT for value in TABLE)
"""``TABLE`` with the final XOR folded in: ``TABLE_FINAL[r ^ b]`` for the last byte."""


def zero_run_table(count: int, *, final: bool = False) -> tuple[int, ...]:
    """Return the register after ``count`` zero bytes, for each starting register.

    With ``final`` the final XOR is folded in. The generated codec feeds a run of
    constant zero bytes (unused payload) with one look-up of such a table.
    """
    out = []
    for register in range(256):
        for _ in range(count):
            register = TABLE[register]
        out.append(register ^ XOR_OUT if final else register)
    return tuple(out)


def crc8_update(register: int, data: Iterable[int]) -> int:
    """Feed ``data`` into a raw CRC register (no init, no final XOR) and return it."""
    table = TABLE
    for byte in data:
        register = table[register ^ byte]
    return register


def crc8_sae_j1850(data: Iterable[int]) -> int:
    """Return the CRC-8 SAE J1850 of ``data`` (init 0xFF, final XOR 0xFF)."""
    return crc8_update(INIT, data) ^ XOR_OUT


def data_id_bytes(frame_id: int) -> bytes:
    """Return the E2E data ID of a frame: its 11-bit ID as two bytes, little-endian."""
    return (frame_id & 0xFFFF).to_bytes(2, "little")


def data_id_register(frame_id: int) -> int:
    """The raw CRC register after a frame's data ID, where its payload bytes start."""
    return crc8_update(INIT, data_id_bytes(frame_id))


def e2e_crc(frame_id: int, payload: bytes | bytearray, crc_byte: int) -> int:
    """Return the E2E CRC of a frame.

    Args:
        frame_id: arbitration ID, used as the data ID.
        payload: the whole payload (DLC bytes), CRC byte included.
        crc_byte: index of the CRC byte in ``payload``; it is skipped.
    """
    register = data_id_register(frame_id)
    register = crc8_update(register, payload[:crc_byte])
    register = crc8_update(register, payload[crc_byte + 1 :])
    return register ^ XOR_OUT

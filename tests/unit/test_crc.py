"""CRC-8 SAE J1850 and the E2E checksum (dadhil.protocol.crc)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dadhil.protocol import crc


def _bitwise_crc8(data: bytes, poly: int = 0x1D, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """Textbook MSB-first CRC-8, one bit at a time (independent of the table)."""
    reg = init
    for byte in data:
        for bit in range(7, -1, -1):
            top = ((reg >> 7) & 1) ^ ((byte >> bit) & 1)
            reg = (reg << 1) & 0xFF
            if top:
                reg ^= poly
    return reg ^ xor_out


def test_check_value() -> None:
    assert crc.crc8_sae_j1850(b"123456789") == 0x4B
    assert crc.CHECK == 0x4B
    assert (crc.POLY, crc.INIT, crc.XOR_OUT) == (0x1D, 0xFF, 0xFF)


# Examples of the AUTOSAR "Specification of CRC Routines" for the SAE J1850 CRC-8.
@pytest.mark.parametrize(
    ("hex_data", "expected"),
    [
        ("00000000", 0x59),
        ("F20183", 0x37),
        ("0FAA0055", 0x79),
        ("00FF5511", 0xB8),
        ("332255AABBCCDDEEFF", 0xCB),
        ("926B55", 0x8C),
        ("FFFFFFFF", 0x74),
    ],
)
def test_known_vectors(hex_data: str, expected: int) -> None:
    assert crc.crc8_sae_j1850(bytes.fromhex(hex_data)) == expected


def test_table_is_the_polynomial() -> None:
    assert len(crc.TABLE) == 256
    assert crc.TABLE[0] == 0
    assert crc.TABLE[1] == 0x1D
    assert crc.TABLE[2] == 0x3A


@given(st.binary(max_size=64))
def test_table_matches_bitwise(data: bytes) -> None:
    assert crc.crc8_sae_j1850(data) == _bitwise_crc8(data)


def test_empty_input_is_init_xor_out() -> None:
    assert crc.crc8_sae_j1850(b"") == 0xFF ^ 0xFF


@given(
    st.integers(min_value=0, max_value=0x7FF),
    st.binary(min_size=8, max_size=8),
    st.integers(min_value=0, max_value=7),
)
def test_e2e_crc_covers_data_id_and_skips_crc_byte(
    frame_id: int, payload: bytes, crc_byte: int
) -> None:
    expected = _bitwise_crc8(
        bytes([frame_id & 0xFF, frame_id >> 8]) + payload[:crc_byte] + payload[crc_byte + 1 :]
    )
    assert crc.e2e_crc(frame_id, payload, crc_byte) == expected
    changed = bytearray(payload)
    changed[crc_byte] ^= 0xFF  # the CRC byte itself is not covered
    assert crc.e2e_crc(frame_id, bytes(changed), crc_byte) == expected


def test_data_id_is_little_endian() -> None:
    assert crc.data_id_bytes(0x181) == b"\x81\x01"
    assert crc.e2e_crc(0x101, bytes(8), 7) != crc.e2e_crc(0x201, bytes(8), 7)


@pytest.mark.parametrize("count", [0, 1, 3, 7])
def test_derived_tables_are_the_byte_loop(count: int) -> None:
    """The generated codec's shortcuts: a run of zero bytes, the last byte with the XOR."""
    plain, final = crc.zero_run_table(count), crc.zero_run_table(count, final=True)
    for register in range(256):
        after = crc.crc8_update(register, bytes(count))
        assert plain[register] == after
        assert final[register] == after ^ crc.XOR_OUT
        assert crc.TABLE_FINAL[register] == crc.crc8_update(0, [register]) ^ crc.XOR_OUT

"""Frame-length formulas of dadhil.bus.busload against known values and hand counts."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dadhil.bus.busload import (
    ERROR_FRAME_BITS,
    FD_LENGTHS,
    FrameBits,
    bus_load,
    classic_frame_bits,
    fd_frame_bits,
    frame_bits,
)


def test_standard_8_byte_frame_is_111_bits_and_135_worst_case() -> None:
    # docs/design.md §4.2: ~111 bits, up to ~135 with stuffing (IFS included)
    assert classic_frame_bits(8, worst_case_stuffing=False) == 111
    assert classic_frame_bits(8) == 135


def test_extended_8_byte_frame_is_131_bits_and_160_worst_case() -> None:
    # Davis et al. 2007: 29-bit ID, 8 bytes, worst case 160 bits with the 3-bit IFS
    assert classic_frame_bits(8, extended=True, worst_case_stuffing=False) == 131
    assert classic_frame_bits(8, extended=True) == 160


def test_empty_frames_and_ifs() -> None:
    assert classic_frame_bits(0, worst_case_stuffing=False) == 47
    assert classic_frame_bits(0) == 47 + 8  # floor((34 - 1) / 4)
    assert classic_frame_bits(8, include_ifs=False) == 132
    assert classic_frame_bits(8, worst_case_stuffing=False, include_ifs=False) == 108


def test_remote_frame_has_no_data_field() -> None:
    assert classic_frame_bits(8, remote=True) == classic_frame_bits(0)


@given(st.integers(0, 8), st.booleans())
def test_classic_formula(n: int, extended: bool) -> None:
    g = 54 if extended else 34
    assert classic_frame_bits(n, extended) == g + 8 * n + 13 + (g + 8 * n - 1) // 4


def test_classic_payload_out_of_range() -> None:
    with pytest.raises(ValueError, match=r"0\.\.8"):
        classic_frame_bits(9)


def test_fd_64_byte_frame_hand_count() -> None:
    # arbitration 17 + (ESI, DLC, data) 517 + stuff count 4 + CRC-21 + 7 fixed stuff
    # + CRC delimiter + ACK, ACK delimiter, EOF 7, IFS 3; stuffing floor(533 / 4) = 133
    no_stuff = fd_frame_bits(64, worst_case_stuffing=False)
    assert no_stuff == FrameBits(nominal=17 + 517 + 4 + 21 + 7 + 1 + 12)
    assert fd_frame_bits(64).total == no_stuff.total + 133


def test_fd_bit_rate_switch_splits_phases() -> None:
    brs = fd_frame_bits(64, bitrate_switch=True)
    assert brs.nominal == 17 + 4 + 12  # arbitration, its stuff bits, tail
    assert brs.data == 517 + 129 + 4 + 21 + 7 + 1
    assert brs.total == fd_frame_bits(64).total
    # 1 Mbit/s nominal, 5 Mbit/s data: ~169 us instead of 712 us
    assert brs.duration(1e6, 5e6) == pytest.approx(33e-6 + 679 / 5e6)
    assert fd_frame_bits(64).duration(1e6) == pytest.approx(712e-6)


def test_fd_crc_length_changes_above_16_bytes() -> None:
    assert (
        fd_frame_bits(20, worst_case_stuffing=False).total
        - fd_frame_bits(16, worst_case_stuffing=False).total
        == 32 + 4 + 1
    )  # 4 more data bytes, 4 more CRC bits, 1 more fixed stuff bit


def test_fd_length_must_be_valid() -> None:
    with pytest.raises(ValueError, match="one of"):
        fd_frame_bits(10)


@given(st.sampled_from(FD_LENGTHS), st.booleans(), st.booleans())
def test_fd_is_never_shorter_than_classic_and_stuffing_adds(
    n: int, extended: bool, brs: bool
) -> None:
    bits = fd_frame_bits(n, extended, bitrate_switch=brs)
    plain = fd_frame_bits(n, extended, bitrate_switch=brs, worst_case_stuffing=False)
    assert bits.total >= plain.total
    assert (bits.data > 0) == brs
    if n <= 8:
        assert bits.total >= classic_frame_bits(n, extended) - 8  # same order as classic


def test_frame_bits_dispatch() -> None:
    assert frame_bits(8) == FrameBits(135)
    assert frame_bits(3, error=True) == FrameBits(ERROR_FRAME_BITS)
    assert frame_bits(8, remote=True) == FrameBits(classic_frame_bits(0))
    assert frame_bits(10, fd=True) == fd_frame_bits(12)  # padded as a controller does
    assert frame_bits(8, extended=True, fd=True, bitrate_switch=True) == fd_frame_bits(
        8, True, bitrate_switch=True
    )


def test_control_cycle_budget_from_design() -> None:
    # one ENC_POS and two drive commands per cycle, 8-byte base frames, 1 kHz, 1 Mbit/s
    # (docs/design.md §4.2: ~300 bits)
    assert 3 * frame_bits(8, worst_case_stuffing=False).total == 333
    cycle = 3 * frame_bits(8).duration(1_000_000)
    assert cycle == pytest.approx(405e-6)
    assert bus_load(1000 * cycle, 1.0) == pytest.approx(0.405)


def test_invalid_rates_and_elapsed() -> None:
    with pytest.raises(ValueError):
        FrameBits(100).duration(0)
    with pytest.raises(ValueError):
        FrameBits(100, 10).duration(1e6, -1)
    with pytest.raises(ValueError):
        bus_load(1.0, 0.0)

"""Serial protocol v1: codec properties, typed errors and the stream decoder."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import serial as ps
from protocol import serial_messages as sm


def message_strategy(cls: type) -> st.SearchStrategy:
    return st.builds(cls, *(st.integers(f.min, f.max) for f in cls.FIELDS))


any_message = st.one_of(*(message_strategy(cls) for cls in sm.ALL_MESSAGES))
seqs = st.integers(0, 255)


def test_crc_is_ccitt_false_check_value() -> None:
    # the catalogued check value of CRC-16/CCITT-FALSE for "123456789"
    assert ps.crc16_ccitt_false(b"123456789") == 0x29B1


@given(any_message, seqs)
def test_that_decode_inverts_encode_for_every_valid_message(msg, seq) -> None:
    frame = ps.encode_frame(msg, seq)
    assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
    assert len(frame) <= sm.MAX_ENCODED_FRAME_BYTES
    decoded = ps.decode_frame(frame)
    assert decoded.msg == msg
    assert decoded.seq == seq


@given(any_message, seqs, st.data())
def test_that_any_single_bit_flip_is_detected(msg, seq, data) -> None:
    body = bytes((1, msg.ID, seq)) + ps.encode_payload(msg)
    body += struct.pack("<H", ps.crc16_ccitt_false(body))
    bit = data.draw(st.integers(0, 8 * len(body) - 1))
    corrupted = bytearray(body)
    corrupted[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ps.ProtocolError):
        ps.decode_frame(ps.cobs.encode(bytes(corrupted)))


def test_that_out_of_range_values_are_refused_when_encoding() -> None:
    with pytest.raises(ps.ValueOutOfRange) as err:
        ps.encode_frame(sm.SetWheelSpeeds(0, 801), 1)
    assert err.value.field == "right_mmps" and err.value.field_index == 1


def test_typed_errors_for_each_kind_of_bad_frame() -> None:
    payload = struct.pack("<hh", 1, 2)
    cases = {
        ps.BadCrc: ps.encode_raw(1, sm.SetWheelSpeeds.ID, 0, payload, crc=0),
        ps.UnsupportedVersion: ps.encode_raw(9, sm.SetWheelSpeeds.ID, 0, payload),
        ps.UnknownType: ps.encode_raw(1, 0x55, 0, b""),
        ps.BadLength: ps.encode_raw(1, sm.SetWheelSpeeds.ID, 0, payload + b"\x00"),
        ps.ValueOutOfRange: ps.encode_raw(1, sm.Configure.ID, 0, struct.pack("<HHB", 1, 1, 1)),
        ps.BadFraming: b"\x05\x01\x00",
        ps.FrameTooLong: b"\x01" * 100,
    }
    for error, frame in cases.items():
        with pytest.raises(error):
            ps.decode_frame(frame)


@settings(max_examples=300)
@given(st.lists(st.binary(max_size=200), max_size=8), any_message, seqs)
def test_that_the_stream_decoder_survives_garbage_and_recovers_the_next_frame(chunks, msg, seq) -> None:
    decoder = ps.StreamDecoder()
    for chunk in chunks:
        decoder.feed(chunk)  # must never raise
    # a delimiter ends whatever garbage is pending; the frame after it must come through intact
    out = decoder.feed(b"\x00" + ps.encode_frame(msg, seq))
    assert out[-1].msg == msg and out[-1].seq == seq


@given(any_message, seqs, st.lists(st.integers(1, 20), min_size=1, max_size=30))
def test_that_frames_split_at_arbitrary_points_decode_once(msg, seq, cuts) -> None:
    data = ps.encode_frame(msg, seq) * 3
    decoder = ps.StreamDecoder()
    got, pos = [], 0
    for cut in cuts:
        got += decoder.feed(data[pos : pos + cut])
        pos += cut
    got += decoder.feed(data[pos:])
    assert [d.msg for d in got] == [msg] * 3
    assert decoder.error_total == 0


def test_that_the_stream_decoder_counts_each_error_kind() -> None:
    decoder = ps.StreamDecoder()
    good = ps.encode_frame(sm.Ping(5), 3)
    decoder.feed(ps.encode_raw(1, sm.Ping.ID, 1, b"\x00" * 4, crc=1))  # crc
    decoder.feed(b"\x41" * 200 + b"\x00")  # oversize, counted once
    decoder.feed(ps.encode_raw(3, sm.Ping.ID, 1, b"\x00" * 4))  # version
    out = decoder.feed(good)
    assert decoder.errors["crc"] == 1
    assert decoder.errors["oversize"] == 1
    assert decoder.errors["version"] == 1
    assert decoder.error_total == 3
    assert [d.msg for d in out] == [sm.Ping(5)]

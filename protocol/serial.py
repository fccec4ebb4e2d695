"""Serial protocol v1 codec: COBS framing, CRC-16/CCITT-FALSE, typed errors, stream decoder.

The message layouts come from the generated ``protocol.serial_messages`` (spec:
``protocol/serial_v1.toml``). Frame before COBS::

    version:u8 | type:u8 | seq:u8 | payload (LE) | crc16:u16 LE   -> COBS -> ... 0x00

Every way a frame can be bad has its own exception, so a counter can say what went wrong.
"""

from __future__ import annotations

import binascii
import struct
from collections import Counter
from dataclasses import dataclass, fields
from typing import Any

from cobs import cobs

from protocol import serial_messages as sm
from protocol.serial_messages import (
    ALL_MESSAGES,
    HEADER_BYTES,
    MAX_ENCODED_FRAME_BYTES,
    MAX_FRAME_BYTES,
    MESSAGES_BY_ID,
    MESSAGES_BY_NAME,
    PROTOCOL_VERSION,
)

__all__ = [
    "ALL_MESSAGES",
    "MESSAGES_BY_ID",
    "MESSAGES_BY_NAME",
    "PROTOCOL_VERSION",
    "BadCrc",
    "BadFraming",
    "BadLength",
    "Decoded",
    "FrameTooLong",
    "ProtocolError",
    "StreamDecoder",
    "UnknownType",
    "UnsupportedVersion",
    "ValueOutOfRange",
    "crc16_ccitt_false",
    "decode_frame",
    "encode_frame",
    "message_from_dict",
    "message_to_dict",
    "sm",
]


class ProtocolError(ValueError):
    """Base of every decoding/encoding error; ``kind`` names the counter it increments."""

    kind = "protocol"


class BadFraming(ProtocolError):
    """COBS decoding failed, or the frame is shorter than header + CRC."""

    kind = "framing"


class FrameTooLong(ProtocolError):
    """More bytes than MAX_ENCODED_FRAME_BYTES arrived before a delimiter."""

    kind = "oversize"


class BadCrc(ProtocolError):
    kind = "crc"


class UnsupportedVersion(ProtocolError):
    kind = "version"

    def __init__(self, got: int) -> None:
        super().__init__(f"protocol version {got} is not supported (this side speaks {PROTOCOL_VERSION})")
        self.got = got


class UnknownType(ProtocolError):
    kind = "unknown_type"

    def __init__(self, type_id: int, seq: int = 0) -> None:
        super().__init__(f"unknown message type 0x{type_id:02x}")
        self.type_id = type_id
        self.seq = seq


class BadLength(ProtocolError):
    kind = "length"

    def __init__(self, name: str, got: int, want: int, seq: int = 0) -> None:
        super().__init__(f"{name}: payload is {got} bytes, expected {want}")
        self.seq = seq


class ValueOutOfRange(ProtocolError):
    kind = "range"

    def __init__(self, name: str, field: str, value: int, lo: int, hi: int, index: int, seq: int = 0) -> None:
        super().__init__(f"{name}.{field} = {value} is outside [{lo}, {hi}]")
        self.field = field
        self.field_index = index
        self.seq = seq


ERROR_KINDS = tuple(
    cls.kind for cls in (BadFraming, FrameTooLong, BadCrc, UnsupportedVersion, UnknownType, BadLength, ValueOutOfRange)
)


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); binascii.crc_hqx is exactly this."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True)
class Decoded:
    """A decoded frame: the message, its sequence number and the protocol version it used."""

    msg: Any
    seq: int
    version: int = PROTOCOL_VERSION


def _check_range(msg: Any, seq: int) -> None:
    for index, spec in enumerate(msg.FIELDS):
        value = getattr(msg, spec.name)
        if not isinstance(value, int) or isinstance(value, bool):
            raise TypeError(f"{msg.NAME}.{spec.name} must be an int, got {type(value).__name__}")
        if not spec.min <= value <= spec.max:
            raise ValueOutOfRange(msg.NAME, spec.name, value, spec.min, spec.max, index, seq)


def encode_payload(msg: Any) -> bytes:
    return struct.pack(msg.STRUCT, *(getattr(msg, f.name) for f in msg.FIELDS))


def encode_frame(msg: Any, seq: int, *, version: int = PROTOCOL_VERSION, check: bool = True) -> bytes:
    """Encode ``msg`` with sequence number ``seq`` into COBS bytes ending in 0x00.

    ``check=False`` lets conformance tests build deliberately out-of-range commands.
    """
    if not 0 <= seq <= 255:
        raise ValueError(f"seq must be 0..255, got {seq}")
    if check:
        _check_range(msg, seq)
    body = bytes((version, msg.ID, seq)) + encode_payload(msg)
    body += struct.pack("<H", crc16_ccitt_false(body))
    return cobs.encode(body) + b"\x00"


def encode_raw(version: int, type_id: int, seq: int, payload: bytes, *, crc: int | None = None) -> bytes:
    """Encode arbitrary header/payload bytes (for tests and vectors of invalid frames)."""
    body = bytes((version, type_id, seq)) + payload
    body += struct.pack("<H", crc16_ccitt_false(body) if crc is None else crc)
    return cobs.encode(body) + b"\x00"


def decode_frame(frame: bytes) -> Decoded:
    """Decode one frame, with or without its trailing 0x00; raises a ProtocolError subclass."""
    if frame.endswith(b"\x00"):
        frame = frame[:-1]
    if len(frame) > MAX_ENCODED_FRAME_BYTES - 1:
        raise FrameTooLong(f"encoded frame is {len(frame)} bytes, max {MAX_ENCODED_FRAME_BYTES - 1}")
    try:
        body = cobs.decode(frame)
    except cobs.DecodeError as exc:
        raise BadFraming(f"COBS: {exc}") from None
    if len(body) < HEADER_BYTES + 2:
        raise BadFraming(f"frame of {len(body)} bytes is shorter than header + CRC")
    if len(body) > MAX_FRAME_BYTES:
        raise FrameTooLong(f"decoded frame is {len(body)} bytes, max {MAX_FRAME_BYTES}")
    (crc,) = struct.unpack_from("<H", body, len(body) - 2)
    if crc != crc16_ccitt_false(body[:-2]):
        raise BadCrc(f"CRC 0x{crc:04x} != 0x{crc16_ccitt_false(body[:-2]):04x}")
    version, type_id, seq = body[0], body[1], body[2]
    if version != PROTOCOL_VERSION:
        raise UnsupportedVersion(version)
    cls = MESSAGES_BY_ID.get(type_id)
    if cls is None:
        raise UnknownType(type_id, seq)
    payload = body[HEADER_BYTES:-2]
    want = struct.calcsize(cls.STRUCT)
    if len(payload) != want:
        raise BadLength(cls.NAME, len(payload), want, seq)
    msg = cls(*struct.unpack(cls.STRUCT, payload))
    _check_range(msg, seq)
    return Decoded(msg, seq, version)


class StreamDecoder:
    """Turns arbitrary byte chunks into decoded frames; never raises on bad input.

    Bytes accumulate until a 0x00 delimiter. A frame that grows past the maximum is discarded
    (and counted once) and the decoder skips to the next delimiter, so it resynchronises after
    any garbage. ``errors`` counts every error kind; ``last_error`` keeps the newest exception.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflowing = False
        self.frames_ok = 0
        self.errors: Counter[str] = Counter({k: 0 for k in ERROR_KINDS})
        self.last_error: ProtocolError | None = None

    def feed(self, data: bytes) -> list[Decoded]:
        out: list[Decoded] = []
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return out
            self._append(data[start:end])
            frame, overflowed = bytes(self._buf), self._overflowing
            self._buf.clear()
            self._overflowing = False
            start = end + 1
            if overflowed:
                continue  # already counted when it overflowed
            if not frame:
                continue  # back-to-back delimiters are idle line, not an error
            try:
                out.append(decode_frame(frame))
                self.frames_ok += 1
            except ProtocolError as exc:
                self.errors[exc.kind] += 1
                self.last_error = exc

    def _append(self, data: bytes) -> None:
        if self._overflowing:
            return
        self._buf += data
        if len(self._buf) > MAX_ENCODED_FRAME_BYTES - 1:
            self._buf.clear()
            self._overflowing = True
            self.errors[FrameTooLong.kind] += 1
            self.last_error = FrameTooLong("no delimiter within the maximum frame length")

    @property
    def error_total(self) -> int:
        return sum(self.errors.values())


def message_to_dict(msg: Any) -> dict[str, Any]:
    return {"type": msg.NAME, **{f.name: getattr(msg, f.name) for f in fields(msg)}}


def message_from_dict(d: dict[str, Any]) -> Any:
    cls = MESSAGES_BY_NAME[d["type"]]
    return cls(**{k: v for k, v in d.items() if k != "type"})

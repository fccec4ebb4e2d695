"""Serial protocol v1 codec: COBS framing, CRC-16/CCITT-FALSE, typed errors, stream decoder.

The message layouts come from the generated ``protocol.serial_messages`` (spec:
``protocol/serial_v1.toml``). Frame before COBS::

    version:u8 | type:u8 | seq:u8 | payload (LE) | crc16:u16 LE   -> COBS -> ... 0x00

Every way a frame can be bad has its own exception, so a counter can say what went wrong.
"""

from __future__ import annotations

import binascii
import operator
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, ClassVar, NamedTuple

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
from udssc.accel import pickle_frozen_dataclasses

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
    "message_from_wire_values",
    "message_to_dict",
    "sm",
]


class ProtocolError(ValueError):
    """Base of every decoding/encoding error; ``kind`` names the counter it increments."""

    kind: ClassVar[str] = "protocol"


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


class _Codec(NamedTuple):
    """A message class's layout, worked out once: every host tick encodes and decodes frames, and
    reading ``FIELDS`` and parsing ``STRUCT`` per frame cost more than the bytes' work."""

    struct: struct.Struct
    names: tuple[str, ...]
    lo: tuple[int, ...]
    hi: tuple[int, ...]
    # the fields whose spec range is narrower than their wire type's: all a decoded value can break
    narrow: tuple[int, ...]
    plain: bool  # built without __init__ (a generated frozen dataclass: no __post_init__, no slots)
    frame: struct.Struct  # version, type, seq and the payload
    values: Callable[[Any], tuple[int, ...]]  # a message's field values in wire order


def _wire_range(code: str) -> tuple[int, int]:
    bits = 8 * struct.calcsize("<" + code)
    return (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if code.islower() else (0, (1 << bits) - 1)


_CODECS: dict[type, _Codec] = {}


def _codec(cls: type) -> _Codec:
    codec = _CODECS.get(cls)
    if codec is None:
        specs = cls.FIELDS  # type: ignore[attr-defined]
        narrow = tuple(i for i, f in enumerate(specs) if (f.min, f.max) != _wire_range(f.struct_code))
        plain = (not hasattr(cls, "__post_init__") and "__slots__" not in vars(cls)
                 and [f.name for f in fields(cls)] == [f.name for f in specs])
        names = tuple(f.name for f in specs)
        # (Any: one name gets the value itself, which typeshed's overload for *names types as a tuple)
        get: Callable[[Any], Any] | None = operator.attrgetter(*names) if names else None
        values: Callable[[Any], tuple[int, ...]] = (
            (lambda m: ()) if get is None else (lambda m: (get(m),)) if len(names) == 1 else get)  # type: ignore[assignment,return-value]
        fmt = cls.STRUCT  # type: ignore[attr-defined]
        codec = _CODECS[cls] = _Codec(struct.Struct(fmt), names, tuple(f.min for f in specs),
                                      tuple(f.max for f in specs), narrow, plain, struct.Struct("<BBB" + fmt[1:]),
                                      values)
    return codec


def encode_payload(msg: Any) -> bytes:
    c = _codec(type(msg))
    return c.struct.pack(*c.values(msg))


def encode_frame(msg: Any, seq: int, *, version: int = PROTOCOL_VERSION, check: bool = True) -> bytes:
    """Encode ``msg`` with sequence number ``seq`` into COBS bytes ending in 0x00.

    ``check=False`` lets conformance tests build deliberately out-of-range commands.
    """
    if not 0 <= seq <= 255:
        raise ValueError(f"seq must be 0..255, got {seq}")
    if not 0 <= version <= 255:
        raise ValueError(f"version must be 0..255, got {version}")
    c = _codec(type(msg))
    values = c.values(msg)
    if check:
        for v, lo, hi in zip(values, c.lo, c.hi, strict=True):
            if type(v) is not int or not lo <= v <= hi:
                _check_range(msg, seq)  # raises, naming the field; or accepts an int subclass in range
    body = c.frame.pack(version, msg.ID, seq, *values)
    return cobs.encode(body + _CRC.pack(binascii.crc_hqx(body, 0xFFFF))) + b"\x00"


_CRC = struct.Struct("<H")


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
    (crc,) = _CRC.unpack_from(body, len(body) - 2)
    if crc != binascii.crc_hqx(body[:-2], 0xFFFF):
        raise BadCrc(f"CRC 0x{crc:04x} != 0x{crc16_ccitt_false(body[:-2]):04x}")
    version, type_id, seq = body[0], body[1], body[2]
    if version != PROTOCOL_VERSION:
        raise UnsupportedVersion(version)
    cls = MESSAGES_BY_ID.get(type_id)
    if cls is None:
        raise UnknownType(type_id, seq)
    c = _codec(cls)
    want = c.struct.size
    if len(body) - HEADER_BYTES - 2 != want:
        raise BadLength(cls.NAME, len(body) - HEADER_BYTES - 2, want, seq)
    values = c.struct.unpack_from(body, HEADER_BYTES)
    for i in c.narrow:  # (a value that fits its wire type can only break a narrower spec range)
        if not c.lo[i] <= values[i] <= c.hi[i]:
            raise ValueOutOfRange(cls.NAME, c.names[i], values[i], c.lo[i], c.hi[i], i, seq)
    # (its own __init__: compiled by mypyc, Decoded is a native class, which has no __dict__ to fill)
    return Decoded(_build(cls, c, values), seq, version)


def _build(cls: type, c: _Codec, values: tuple[int, ...] | list[int]) -> Any:
    if c.plain:
        # the frozen dataclass filled without its __init__ (a setattr per field: twenty for a
        # telemetry frame, the frame's largest cost), every field checked by the caller
        msg: Any = object.__new__(cls)
        msg.__dict__.update(zip(c.names, values, strict=True))
        return msg
    return cls(*values)


def message_from_wire_values(cls: type, values: tuple[int, ...] | list[int], seq: int = 0) -> Any:
    """The message of ``cls`` whose payload unpacks to ``values`` (ints of the fields' wire types, in
    wire order: what a decoder of the generated C header gives), range-checked as :func:`decode_frame`
    checks a payload; raises :class:`ValueOutOfRange` (or :class:`BadLength` for a wrong count)."""
    c = _codec(cls)
    if len(values) != len(c.names):
        raise BadLength(cls.NAME, len(values), len(c.names), seq)  # type: ignore[attr-defined]
    for i in c.narrow:
        if not c.lo[i] <= values[i] <= c.hi[i]:
            raise ValueOutOfRange(cls.NAME, c.names[i], values[i], c.lo[i], c.hi[i], i, seq)  # type: ignore[attr-defined]
    return _build(cls, c, values)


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
        if not self._buf and not self._overflowing and data.endswith(b"\x00"):
            # whole frames, nothing pending (a host reading its line every tick): split them at once
            for frame in data[:-1].split(b"\x00"):
                if not frame:
                    continue  # back-to-back delimiters are idle line, not an error
                if len(frame) > MAX_ENCODED_FRAME_BYTES - 1:  # as _append would have counted it
                    self.errors[FrameTooLong.kind] += 1
                    self.last_error = FrameTooLong("no delimiter within the maximum frame length")
                    continue
                self._decode_into(frame, out)
            return out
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
            self._decode_into(frame, out)

    def _decode_into(self, frame: bytes, out: list[Any]) -> None:
        """Decode one delimited frame into ``out``; a bad one is counted by kind, never raised."""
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


pickle_frozen_dataclasses(globals())  # (compiled by mypyc: see udssc/accel.py; pure Python: nothing)

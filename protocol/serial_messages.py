"""generated from protocol/serial_v1.toml by protocol/gen.py -- do not edit.

One frozen dataclass per serial message; field values are raw wire integers
(physical value = raw * scale). Use protocol.serial to encode and decode frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

PROTOCOL_VERSION = 1
HEADER_BYTES = 3
CRC_BYTES = 2
MAX_PAYLOAD_BYTES = 48
MAX_FRAME_BYTES = HEADER_BYTES + MAX_PAYLOAD_BYTES + CRC_BYTES
MAX_ENCODED_FRAME_BYTES = 55

NACK_REASONS = {
    1: 'out_of_range',
    2: 'bad_length',
    3: 'unknown_type',
    4: 'invalid_state',
}
NACK_OUT_OF_RANGE = 1
NACK_BAD_LENGTH = 2
NACK_UNKNOWN_TYPE = 3
NACK_INVALID_STATE = 4

STATUS_WATCHDOG_TRIPPED = 0x0001
STATUS_MOTORS_ENABLED = 0x0002
STATUS_SATURATED_LEFT = 0x0004
STATUS_SATURATED_RIGHT = 0x0008
STATUS_LOW_BATTERY = 0x0010
STATUS_RX_OVERFLOW = 0x0020
STATUS_BOOTED = 0x0040
STATUS_WHEELS_CALIBRATED = 0x0080

DEFAULT_KP_MILLI = 600
DEFAULT_WATCHDOG_MS = 200
DEFAULT_TELEMETRY_HZ = 50
DEFAULT_WHEEL_SCALE = 10000
DEFAULT_CMD_GAIN = 10000


@dataclass(frozen=True)
class FieldSpec:
    name: str
    struct_code: str
    unit: str
    scale: float
    min: int
    max: int


@dataclass(frozen=True)
class SetWheelSpeeds:
    """Desired wheel speeds; (re)arms the command watchdog and resumes after a trip."""

    ID: ClassVar[int] = 0x01
    NAME: ClassVar[str] = 'set_wheel_speeds'
    DIRECTION: ClassVar[str] = 'host_to_fw'
    ACK: ClassVar[bool] = True
    STRUCT: ClassVar[str] = '<hh'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('left_mmps', 'h', 'mm/s', 1, -800, 800),
        FieldSpec('right_mmps', 'h', 'mm/s', 1, -800, 800),
    )
    left_mmps: int = 0
    right_mmps: int = 0


@dataclass(frozen=True)
class Stop:
    """Both wheels to zero now (targets and PWM)."""

    ID: ClassVar[int] = 0x02
    NAME: ClassVar[str] = 'stop'
    DIRECTION: ClassVar[str] = 'host_to_fw'
    ACK: ClassVar[bool] = True
    STRUCT: ClassVar[str] = '<'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
    )


@dataclass(frozen=True)
class Configure:
    """Wheel-loop gain, command-watchdog timeout and telemetry rate."""

    ID: ClassVar[int] = 0x03
    NAME: ClassVar[str] = 'configure'
    DIRECTION: ClassVar[str] = 'host_to_fw'
    ACK: ClassVar[bool] = True
    STRUCT: ClassVar[str] = '<HHB'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('kp_milli', 'H', 'duty/(mm/s)', 0.001, 0, 5000),
        FieldSpec('watchdog_ms', 'H', 'ms', 1, 50, 2000),
        FieldSpec('telemetry_hz', 'B', 'Hz', 1, 1, 100),
    )
    kp_milli: int = 0
    watchdog_ms: int = 0
    telemetry_hz: int = 0


@dataclass(frozen=True)
class Ping:
    """Answered by pong with the same token (round-trip latency)."""

    ID: ClassVar[int] = 0x04
    NAME: ClassVar[str] = 'ping'
    DIRECTION: ClassVar[str] = 'host_to_fw'
    ACK: ClassVar[bool] = False
    STRUCT: ClassVar[str] = '<I'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('token', 'I', '', 1, 0, 4294967295),
    )
    token: int = 0


@dataclass(frozen=True)
class EnterBootloader:
    """Write the Caterina key and let the hardware watchdog reset into the bootloader."""

    ID: ClassVar[int] = 0x05
    NAME: ClassVar[str] = 'enter_bootloader'
    DIRECTION: ClassVar[str] = 'host_to_fw'
    ACK: ClassVar[bool] = True
    STRUCT: ClassVar[str] = '<H'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('magic', 'H', '', 1, 45063, 45063),
    )
    magic: int = 0


@dataclass(frozen=True)
class RequestHello:
    """Asks for a hello frame (a host that connects after boot missed the first one)."""

    ID: ClassVar[int] = 0x06
    NAME: ClassVar[str] = 'request_hello'
    DIRECTION: ClassVar[str] = 'host_to_fw'
    ACK: ClassVar[bool] = False
    STRUCT: ClassVar[str] = '<'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
    )


@dataclass(frozen=True)
class ConfigureWheels:
    """Per-wheel calibration: speeds in ground mm/s (wheel scale), command gain to the loop target."""

    ID: ClassVar[int] = 0x07
    NAME: ClassVar[str] = 'configure_wheels'
    DIRECTION: ClassVar[str] = 'host_to_fw'
    ACK: ClassVar[bool] = True
    STRUCT: ClassVar[str] = '<HHHH'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('left_wheel_scale', 'H', 'ground mm per nominal mm', 0.0001, 5000, 20000),
        FieldSpec('right_wheel_scale', 'H', 'ground mm per nominal mm', 0.0001, 5000, 20000),
        FieldSpec('left_cmd_gain', 'H', 'loop target per commanded mm/s', 0.0001, 5000, 20000),
        FieldSpec('right_cmd_gain', 'H', 'loop target per commanded mm/s', 0.0001, 5000, 20000),
    )
    left_wheel_scale: int = 0
    right_wheel_scale: int = 0
    left_cmd_gain: int = 0
    right_cmd_gain: int = 0


@dataclass(frozen=True)
class Hello:
    """Sent at boot and on request_hello."""

    ID: ClassVar[int] = 0x81
    NAME: ClassVar[str] = 'hello'
    DIRECTION: ClassVar[str] = 'fw_to_host'
    ACK: ClassVar[bool] = False
    STRUCT: ClassVar[str] = '<BBBBIB'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('protocol_version', 'B', '', 1, 0, 255),
        FieldSpec('fw_major', 'B', '', 1, 0, 255),
        FieldSpec('fw_minor', 'B', '', 1, 0, 255),
        FieldSpec('fw_patch', 'B', '', 1, 0, 255),
        FieldSpec('build_id', 'I', '', 1, 0, 4294967295),
        FieldSpec('reset_cause', 'B', 'MCUSR bits', 1, 0, 255),
    )
    protocol_version: int = 0
    fw_major: int = 0
    fw_minor: int = 0
    fw_patch: int = 0
    build_id: int = 0
    reset_cause: int = 0


@dataclass(frozen=True)
class Telemetry:
    """Periodic state at telemetry_hz."""

    ID: ClassVar[int] = 0x82
    NAME: ClassVar[str] = 'telemetry'
    DIRECTION: ClassVar[str] = 'fw_to_host'
    ACK: ClassVar[bool] = False
    STRUCT: ClassVar[str] = '<IiihhhhhhHHBHHHHHHHH'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('fw_time_ms', 'I', 'ms', 1, 0, 4294967295),
        FieldSpec('enc_left', 'i', 'counts', 1, -2147483648, 2147483647),
        FieldSpec('enc_right', 'i', 'counts', 1, -2147483648, 2147483647),
        FieldSpec('speed_left_mmps', 'h', 'mm/s', 1, -32768, 32767),
        FieldSpec('speed_right_mmps', 'h', 'mm/s', 1, -32768, 32767),
        FieldSpec('target_left_mmps', 'h', 'mm/s', 1, -800, 800),
        FieldSpec('target_right_mmps', 'h', 'mm/s', 1, -800, 800),
        FieldSpec('pwm_left', 'h', 'duty (of 400)', 1, -400, 400),
        FieldSpec('pwm_right', 'h', 'duty (of 400)', 1, -400, 400),
        FieldSpec('battery_mv', 'H', 'mV', 1, 0, 65535),
        FieldSpec('status_flags', 'H', 'bits', 1, 0, 65535),
        FieldSpec('last_cmd_seq', 'B', '', 1, 0, 255),
        FieldSpec('err_crc', 'H', 'count', 1, 0, 65535),
        FieldSpec('err_framing', 'H', 'count', 1, 0, 65535),
        FieldSpec('err_length', 'H', 'count', 1, 0, 65535),
        FieldSpec('err_version', 'H', 'count', 1, 0, 65535),
        FieldSpec('err_unknown_type', 'H', 'count', 1, 0, 65535),
        FieldSpec('err_range', 'H', 'count', 1, 0, 65535),
        FieldSpec('err_encoder', 'H', 'count', 1, 0, 65535),
        FieldSpec('watchdog_trips', 'H', 'count', 1, 0, 65535),
    )
    fw_time_ms: int = 0
    enc_left: int = 0
    enc_right: int = 0
    speed_left_mmps: int = 0
    speed_right_mmps: int = 0
    target_left_mmps: int = 0
    target_right_mmps: int = 0
    pwm_left: int = 0
    pwm_right: int = 0
    battery_mv: int = 0
    status_flags: int = 0
    last_cmd_seq: int = 0
    err_crc: int = 0
    err_framing: int = 0
    err_length: int = 0
    err_version: int = 0
    err_unknown_type: int = 0
    err_range: int = 0
    err_encoder: int = 0
    watchdog_trips: int = 0


@dataclass(frozen=True)
class Ack:
    """A command with ack = true was accepted."""

    ID: ClassVar[int] = 0x83
    NAME: ClassVar[str] = 'ack'
    DIRECTION: ClassVar[str] = 'fw_to_host'
    ACK: ClassVar[bool] = False
    STRUCT: ClassVar[str] = '<BB'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('acked_seq', 'B', '', 1, 0, 255),
        FieldSpec('acked_type', 'B', '', 1, 0, 255),
    )
    acked_seq: int = 0
    acked_type: int = 0


@dataclass(frozen=True)
class Nack:
    """A command was refused and changed nothing; reason from [nack_reasons]."""

    ID: ClassVar[int] = 0x84
    NAME: ClassVar[str] = 'nack'
    DIRECTION: ClassVar[str] = 'fw_to_host'
    ACK: ClassVar[bool] = False
    STRUCT: ClassVar[str] = '<BBBB'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('nacked_seq', 'B', '', 1, 0, 255),
        FieldSpec('nacked_type', 'B', '', 1, 0, 255),
        FieldSpec('reason', 'B', '', 1, 1, 4),
        FieldSpec('field_index', 'B', '', 1, 0, 255),
    )
    nacked_seq: int = 0
    nacked_type: int = 0
    reason: int = 0
    field_index: int = 0


@dataclass(frozen=True)
class Pong:
    """Answer to ping."""

    ID: ClassVar[int] = 0x85
    NAME: ClassVar[str] = 'pong'
    DIRECTION: ClassVar[str] = 'fw_to_host'
    ACK: ClassVar[bool] = False
    STRUCT: ClassVar[str] = '<II'
    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec('token', 'I', '', 1, 0, 4294967295),
        FieldSpec('fw_time_ms', 'I', 'ms', 1, 0, 4294967295),
    )
    token: int = 0
    fw_time_ms: int = 0


ALL_MESSAGES = (
    SetWheelSpeeds,
    Stop,
    Configure,
    Ping,
    EnterBootloader,
    RequestHello,
    ConfigureWheels,
    Hello,
    Telemetry,
    Ack,
    Nack,
    Pong,
)
MESSAGES_BY_ID = {m.ID: m for m in ALL_MESSAGES}
MESSAGES_BY_NAME = {m.NAME: m for m in ALL_MESSAGES}

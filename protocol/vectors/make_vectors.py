"""Write ``serial_v1.json``: conformance vectors for every implementation of serial protocol v1.

Run once when the protocol changes (``python -m protocol.vectors.make_vectors``) and review
the diff: the committed JSON is the reference that the Python codec, the firmware's host
tests, the emulator and the simavr target are all checked against.

Each valid case gives the message, its exact frame bytes and, for host->firmware
messages, the response the firmware must send. Each invalid case gives bytes, the Python
error kind, the firmware counter it must increment and the response (null = silently dropped).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

from protocol import serial as ps
from protocol import serial_messages as sm

OUT = Path(__file__).resolve().parent / "serial_v1.json"


def _valid_cases() -> list[tuple[str, object, int]]:
    return [
        ("set_wheel_speeds zero", sm.SetWheelSpeeds(0, 0), 0),
        ("set_wheel_speeds forward 300", sm.SetWheelSpeeds(300, 300), 1),
        ("set_wheel_speeds spin", sm.SetWheelSpeeds(-250, 250), 2),
        ("set_wheel_speeds limits", sm.SetWheelSpeeds(-800, 800), 255),
        ("set_wheel_speeds value with zero bytes", sm.SetWheelSpeeds(256, -256), 0),
        ("stop", sm.Stop(), 3),
        ("configure defaults", sm.Configure(600, 200, 50), 4),
        ("configure minimum", sm.Configure(0, 50, 1), 5),
        ("configure maximum", sm.Configure(5000, 2000, 100), 6),
        ("ping zero token", sm.Ping(0), 7),
        ("ping max token", sm.Ping(0xFFFFFFFF), 8),
        ("enter_bootloader", sm.EnterBootloader(0xB007), 9),
        ("request_hello", sm.RequestHello(), 10),
        ("configure_wheels limits", sm.ConfigureWheels(5000, 20000, 20000, 5000), 11),
        ("configure_wheels nominal", sm.ConfigureWheels(10000, 10000, 10000, 10000), 12),
        ("hello", sm.Hello(1, 0, 1, 0, 0xDEADBEEF, 0x01), 0),
        ("hello after watchdog reset", sm.Hello(1, 2, 3, 4, 0x00000000, 0x08), 1),
        (
            "telemetry idle",
            sm.Telemetry(1000, 0, 0, 0, 0, 0, 0, 0, 0, 7400, sm.STATUS_WATCHDOG_TRIPPED, 0, *([0] * 8)),
            2,
        ),
        (
            "telemetry moving",
            sm.Telemetry(
                123456, 9100, -9100, 301, -299, 300, -300, 171, -172, 7612,
                sm.STATUS_MOTORS_ENABLED, 42, 1, 2, 3, 4, 5, 6, 7, 8,
            ),
            3,
        ),
        (
            "telemetry extremes",
            sm.Telemetry(
                0xFFFFFFFF, -(2**31), 2**31 - 1, -32768, 32767, -800, 800, -400, 400, 0,
                0xFFFF, 255, 65535, 65535, 65535, 65535, 65535, 65535, 65535, 65535,
            ),
            4,
        ),
        ("ack", sm.Ack(17, sm.SetWheelSpeeds.ID), 5),
        ("nack out of range", sm.Nack(18, sm.SetWheelSpeeds.ID, sm.NACK_OUT_OF_RANGE, 0), 6),
        ("nack unknown type", sm.Nack(19, 0x7F, sm.NACK_UNKNOWN_TYPE, 0), 7),
        ("pong", sm.Pong(0x01020304, 5000), 8),
    ]


def _response_to(msg: object, seq: int) -> dict | None:
    if msg.DIRECTION != "host_to_fw":
        return None
    if msg.ACK:
        return ps.message_to_dict(sm.Ack(seq, msg.ID))
    if isinstance(msg, sm.Ping):
        return {"type": "pong", "token": msg.token}
    if isinstance(msg, sm.RequestHello):
        return {"type": "hello", "protocol_version": sm.PROTOCOL_VERSION}
    return None


def _invalid_cases() -> list[dict]:
    good = ps.encode_frame(sm.SetWheelSpeeds(100, 100), 20)
    body = bytes((1, sm.SetWheelSpeeds.ID, 21)) + struct.pack("<hh", 100, 100)
    cases = [
        ("bad crc", ps.encode_raw(1, sm.SetWheelSpeeds.ID, 21, struct.pack("<hh", 100, 100), crc=0x1234),
         "crc", "err_crc", None),
        ("truncated frame (last payload byte and crc missing)", ps.cobs.encode(body[:-1]) + b"\x00",
         "crc", "err_crc", None),
        ("shorter than header + crc", ps.cobs.encode(b"\x01\x01") + b"\x00", "framing", "err_framing", None),
        ("cobs code byte points past the end", bytes((0x09, 0x01, 0x01)) + b"\x00", "framing", "err_framing", None),
        ("oversized frame", bytes([0x41] * 80) + b"\x00", "oversize", "err_framing", None),
        ("unsupported version", ps.encode_raw(2, sm.SetWheelSpeeds.ID, 22, struct.pack("<hh", 1, 1)),
         "version", "err_version", None),
        ("unknown type", ps.encode_raw(1, 0x7F, 23, b""), "unknown_type", "err_unknown_type",
         ps.message_to_dict(sm.Nack(23, 0x7F, sm.NACK_UNKNOWN_TYPE, 0))),
        ("firmware->host type sent to the firmware", ps.encode_raw(1, sm.Pong.ID, 24, bytes(8)),
         "ok", "err_unknown_type", ps.message_to_dict(sm.Nack(24, sm.Pong.ID, sm.NACK_UNKNOWN_TYPE, 0))),
        ("payload too short", ps.encode_raw(1, sm.SetWheelSpeeds.ID, 25, b"\x01\x00"), "length", "err_length",
         ps.message_to_dict(sm.Nack(25, sm.SetWheelSpeeds.ID, sm.NACK_BAD_LENGTH, 0))),
        ("payload too long", ps.encode_raw(1, sm.Stop.ID, 26, b"\x00"), "length", "err_length",
         ps.message_to_dict(sm.Nack(26, sm.Stop.ID, sm.NACK_BAD_LENGTH, 0))),
        ("left wheel speed out of range", ps.encode_raw(1, sm.SetWheelSpeeds.ID, 27, struct.pack("<hh", 900, 0)),
         "range", "err_range", ps.message_to_dict(sm.Nack(27, sm.SetWheelSpeeds.ID, sm.NACK_OUT_OF_RANGE, 0))),
        ("right wheel speed out of range", ps.encode_raw(1, sm.SetWheelSpeeds.ID, 28, struct.pack("<hh", 0, -801)),
         "range", "err_range", ps.message_to_dict(sm.Nack(28, sm.SetWheelSpeeds.ID, sm.NACK_OUT_OF_RANGE, 1))),
        ("watchdog timeout below 50 ms", ps.encode_raw(1, sm.Configure.ID, 29, struct.pack("<HHB", 600, 20, 50)),
         "range", "err_range", ps.message_to_dict(sm.Nack(29, sm.Configure.ID, sm.NACK_OUT_OF_RANGE, 1))),
        ("telemetry rate 0 Hz", ps.encode_raw(1, sm.Configure.ID, 30, struct.pack("<HHB", 600, 200, 0)),
         "range", "err_range", ps.message_to_dict(sm.Nack(30, sm.Configure.ID, sm.NACK_OUT_OF_RANGE, 2))),
        ("bootloader without the magic", ps.encode_raw(1, sm.EnterBootloader.ID, 31, struct.pack("<H", 0x1234)),
         "range", "err_range", ps.message_to_dict(sm.Nack(31, sm.EnterBootloader.ID, sm.NACK_OUT_OF_RANGE, 0))),
        ("wheel scale below 0.5", ps.encode_raw(1, sm.ConfigureWheels.ID, 32,
                                                struct.pack("<HHHH", 4999, 10000, 10000, 10000)),
         "range", "err_range", ps.message_to_dict(sm.Nack(32, sm.ConfigureWheels.ID, sm.NACK_OUT_OF_RANGE, 0))),
        ("command gain above 2", ps.encode_raw(1, sm.ConfigureWheels.ID, 33,
                                               struct.pack("<HHHH", 10000, 10000, 10000, 20001)),
         "range", "err_range", ps.message_to_dict(sm.Nack(33, sm.ConfigureWheels.ID, sm.NACK_OUT_OF_RANGE, 3))),
        ("configure_wheels too short", ps.encode_raw(1, sm.ConfigureWheels.ID, 34, struct.pack("<HHH", 1, 1, 1)),
         "length", "err_length", ps.message_to_dict(sm.Nack(34, sm.ConfigureWheels.ID, sm.NACK_BAD_LENGTH, 0))),
    ]
    out = []
    for name, data, kind, counter, response in cases:
        out.append({"name": name, "bytes": data.hex(), "error": kind, "fw_counter": counter, "response": response})
    assert good  # the valid frame the conformance suite sends after each invalid one
    return out


def build() -> dict:
    valid = []
    for name, msg, seq in _valid_cases():
        valid.append({
            "name": name,
            "seq": seq,
            "message": ps.message_to_dict(msg),
            "direction": msg.DIRECTION,
            "bytes": ps.encode_frame(msg, seq).hex(),
            "response": _response_to(msg, seq),
        })
    return {
        "schema": "udssc.serial.vectors/1",
        "protocol_version": sm.PROTOCOL_VERSION,
        "notes": "bytes are the complete COBS-encoded frame including the 0x00 delimiter; "
        "'response' is what the firmware must answer (null: nothing); for pong only 'token' and for "
        "hello only 'protocol_version' are fixed. 'error' is the Python codec's error kind "
        "('ok' = decodes, but the firmware must refuse it), 'fw_counter' the telemetry counter the "
        "firmware increments.",
        "valid": valid,
        "invalid": _invalid_cases(),
    }


def main() -> None:
    OUT.write_text(json.dumps(build(), indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()

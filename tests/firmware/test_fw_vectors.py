"""Every vector of protocol/vectors/serial_v1.json through the firmware core (ctypes).

host->firmware frames must get exactly the listed response; invalid frames must be dropped or
nacked as listed and increment exactly the listed telemetry counter (and no other); frames of
firmware->host types sent to the firmware are refused as unknown types; the firmware's own
encoder produces the listed bytes.
"""

from __future__ import annotations

import ctypes
import json
from pathlib import Path

import pytest

from protocol import serial

VECTORS = json.loads((Path(__file__).resolve().parents[2] / "protocol/vectors/serial_v1.json").read_text())
COUNTERS = ("err_crc", "err_framing", "err_length", "err_version", "err_unknown_type", "err_range")
HOST_TO_FW = [v for v in VECTORS["valid"] if v["direction"] == "host_to_fw"]
FW_TO_HOST = [v for v in VECTORS["valid"] if v["direction"] == "fw_to_host"]


def counters(telemetry) -> dict[str, int]:
    return {c: getattr(telemetry, c) for c in COUNTERS}


def check_response(frames: list[serial.Decoded], expected: dict | None) -> None:
    if expected is None:
        assert frames == []
        return
    assert len(frames) == 1, frames
    got = serial.message_to_dict(frames[0].msg)
    for key, value in expected.items():
        assert got[key] == value, (key, got)


def test_vectors_file_has_every_kind_of_case() -> None:
    assert len(HOST_TO_FW) >= 10
    assert len(FW_TO_HOST) >= 5
    assert len(VECTORS["invalid"]) >= 10


@pytest.mark.parametrize("vec", HOST_TO_FW, ids=[v["name"] for v in HOST_TO_FW])
def test_valid_host_to_fw_vector_gets_its_response(core, vec) -> None:
    before = counters(core.next_telemetry())

    core.send(bytes.fromhex(vec["bytes"]))
    frames = core.frames()

    check_response(frames, vec["response"])
    if vec["response"]["type"] in ("ack", "nack"):
        assert frames[0].seq == vec["seq"]
    assert counters(core.next_telemetry()) == before


@pytest.mark.parametrize("vec", VECTORS["invalid"], ids=[v["name"] for v in VECTORS["invalid"]])
def test_invalid_vector_is_refused_and_counted(core, vec) -> None:
    before = counters(core.next_telemetry())
    targets_before = (core.pwm(), core.time_ms())

    core.send(bytes.fromhex(vec["bytes"]))
    frames = core.frames()
    after = counters(core.next_telemetry())

    check_response(frames, vec["response"])
    expected = dict(before)
    expected[vec["fw_counter"]] += 1
    assert after == expected
    assert core.pwm() == targets_before[0] == (0, 0)


@pytest.mark.parametrize("vec", FW_TO_HOST, ids=[v["name"] for v in FW_TO_HOST])
def test_fw_to_host_vector_sent_to_the_firmware_is_an_unknown_type(core, vec) -> None:
    decoded = serial.decode_frame(bytes.fromhex(vec["bytes"]))
    before = counters(core.next_telemetry())

    core.send(bytes.fromhex(vec["bytes"]))
    frames = core.frames()

    check_response(frames, {"type": "nack", "nacked_seq": vec["seq"], "nacked_type": decoded.msg.ID, "reason": 3})
    assert counters(core.next_telemetry())["err_unknown_type"] == before["err_unknown_type"] + 1


@pytest.mark.parametrize("vec", FW_TO_HOST, ids=[v["name"] for v in FW_TO_HOST])
def test_firmware_frame_encoder_reproduces_the_fw_to_host_vector_bytes(core_lib, vec) -> None:
    msg = serial.message_from_dict(vec["message"])
    payload = serial.encode_payload(msg)
    out = (ctypes.c_uint8 * 64)()

    n = core_lib.frame_encode(msg.ID, vec["seq"], payload, len(payload), out)

    assert bytes(out[:n]).hex() == vec["bytes"]


def test_boot_hello_is_the_hello_vector(make_core) -> None:
    vec = next(v for v in FW_TO_HOST if v["name"] == "hello")
    m = vec["message"]

    c = make_core(reset_cause=m["reset_cause"], build_id=m["build_id"])

    assert c.pop().hex() == vec["bytes"]


def test_all_vectors_as_one_stream_resynchronise_and_count_every_error(core) -> None:
    # one receive stream; the transmit queue is drained between frames as the main loop does
    chunks = [bytes.fromhex(v["bytes"]) for v in VECTORS["invalid"] + HOST_TO_FW]
    expected = {c: 0 for c in COUNTERS}
    for v in VECTORS["invalid"]:
        expected[v["fw_counter"]] += 1
    want_responses = [v["response"] for v in VECTORS["invalid"] + HOST_TO_FW if v["response"] is not None]
    core.send(b"\x00\x00")

    frames = []
    for chunk in chunks:
        core.send(chunk)
        frames += core.frames()

    assert len(frames) == len(want_responses)
    for got, want in zip(frames, want_responses, strict=True):
        check_response([got], want)
    assert counters(core.next_telemetry()) == expected

"""The committed conformance vectors agree with the Python codec (the firmware is checked against
the same file in tests/firmware and tests/conformance)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from protocol import serial as ps

VECTORS = json.loads((Path(__file__).parents[2] / "protocol" / "vectors" / "serial_v1.json").read_text())


def test_vector_file_has_enough_cases() -> None:
    assert VECTORS["protocol_version"] == ps.PROTOCOL_VERSION
    assert len(VECTORS["valid"]) >= 20
    assert len(VECTORS["invalid"]) >= 10
    covered = {case["message"]["type"] for case in VECTORS["valid"]}
    assert covered == set(ps.MESSAGES_BY_NAME), "every message type has a vector"


@pytest.mark.parametrize("case", VECTORS["valid"], ids=lambda c: c["name"])
def test_valid_vector_encodes_to_exact_bytes_and_back(case) -> None:
    msg = ps.message_from_dict(case["message"])
    assert ps.encode_frame(msg, case["seq"]).hex() == case["bytes"]
    decoded = ps.decode_frame(bytes.fromhex(case["bytes"]))
    assert decoded.msg == msg and decoded.seq == case["seq"]


@pytest.mark.parametrize("case", VECTORS["invalid"], ids=lambda c: c["name"])
def test_invalid_vector_raises_the_expected_error(case) -> None:
    data = bytes.fromhex(case["bytes"])
    if case["error"] == "ok":
        assert ps.decode_frame(data).msg.DIRECTION == "fw_to_host"  # legal frame, wrong direction
        return
    with pytest.raises(ps.ProtocolError) as err:
        ps.decode_frame(data)
    assert err.value.kind == case["error"]
    decoder = ps.StreamDecoder()
    assert decoder.feed(data) == []
    assert decoder.errors[case["error"]] == 1

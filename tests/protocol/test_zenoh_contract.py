"""Zenoh contract v1: strict payload decoding and the key expressions."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import zenoh_v1 as z

POSE = z.Pose("car3", 12.5, 0.25, -0.5, 1.0)
INFO = z.InfoSet("car3", 3.0, "main", 0, "merge1", "control", 0.4, 0.2, 2, 1, 1.0, 6.0, 8.0, True)
TELEM = z.CarTelemetry("car3", 1.0, "running", "", 0.1, 0.2, 0.3, 0.2, True, True, 7400, "0.1.0", "0.1.0", 0.004,
                       {"crc": 1})
QUEUE = z.QueueSnapshot(
    "merge1", 2.0, 7, (z.QueueEntry("a", 1, 1, "main", 1.0), z.QueueEntry("b", 2, 2, "secondary", 1.5))
)
BATCH = z.PoseBatch(12.52, (POSE, z.Pose("car4", 12.51, 1.0, 2.0, -1.0, False, ("missing",), 12.52)))
DIGEST = z.InfoDigest(3.5, 0.5, (INFO, z.InfoSet("car4", 3.4, "secondary", 0, "merge1", "approach", -0.3, 0.2, 0, 0,
                                                  0.0, 0.0, 0.0, True)))
SAMPLES = [
    POSE, INFO, TELEM, QUEUE, BATCH, DIGEST,
    z.FleetCommand("estop", 1.0, "test"),
    z.SafetyEvent("near_miss", 1, "a", "b", 0.12),
    z.FleetStatus(1.0, (z.FleetCar("a", True, "1.0.0", "0.1.0", 7400, "running", 0.9),)),
    z.SimClock(3, 0.06, 0.02),
    z.SimReady("mainframe", 3, 0.06),
]


@pytest.mark.parametrize("payload", SAMPLES, ids=lambda p: type(p).__name__)
def test_that_every_payload_round_trips(payload) -> None:
    assert z.decode(type(payload), z.encode(payload)) == payload


def _mutated(payload, **changes) -> bytes:
    data = json.loads(z.encode(payload))
    data.update(changes)
    return json.dumps(data).encode()


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b"not json", "json"),
        (b"[1, 2]", "wrong_type"),
        (_mutated(POSE, schema="udssc.pose/2"), "schema"),
        (_mutated(POSE, x_m="0.1"), "wrong_type"),
        (_mutated(POSE, valid=1), "wrong_type"),
        (_mutated(POSE, x_m=1e6), "out_of_range"),
        (_mutated(POSE, surprise=1), "unknown_field"),
        (json.dumps({k: v for k, v in json.loads(z.encode(POSE)).items() if k != "x_m"}).encode(), "missing_field"),
        (z.encode(POSE).replace(b'"x_m":0.25', b'"x_m":NaN'), "not_finite"),
        (z.encode(POSE).replace(b'"x_m":0.25', b'"x_m":Infinity'), "not_finite"),
        (_mutated(INFO, region="parking"), "out_of_range"),
        (_mutated(INFO, queue_j=3), "out_of_range"),
        (_mutated(QUEUE, entries=[{"car_id": "a", "i": 1, "j": 1, "road": "main"}]), "missing_field"),
        (_mutated(TELEM, counters={"crc": 1.5}), "wrong_type"),
        (_mutated(BATCH, poses=[json.loads(z.encode(POSE)) | {"yaw_rad": 4.0}]), "out_of_range"),
        (_mutated(BATCH, poses={"car3": json.loads(z.encode(POSE))}), "wrong_type"),
        (_mutated(DIGEST, period_s=-0.5), "out_of_range"),
        (_mutated(DIGEST, infos=[json.loads(z.encode(INFO)) | {"region": "parking"}]), "out_of_range"),
    ],
)
def test_that_bad_payloads_are_rejected_with_a_typed_kind(payload, kind) -> None:
    try:
        schema = json.loads(payload).get("schema")
    except (ValueError, AttributeError):
        schema = None
    cls = z.PAYLOADS_BY_SCHEMA.get(schema, z.Pose)
    with pytest.raises(z.PayloadError) as err:
        z.decode(cls, payload)
    assert err.value.kind == kind
    stats = z.DecodeStats()
    assert stats.decode(cls, payload) is None
    assert stats.rejected[kind] == 1 and stats.ok == 0


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_that_arbitrary_bytes_never_escape_decode_stats(data) -> None:
    stats = z.DecodeStats()
    for cls in z.PAYLOADS:
        stats.decode(cls, data)
    assert stats.rejected.get("internal", 0) == 0
    assert stats.ok + stats.rejected_total == len(z.PAYLOADS)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6,
)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from([f.name for f in z.fields(z.InfoSet)]), json_values))
def test_that_arbitrary_json_objects_are_decoded_or_rejected_never_crash(obj) -> None:
    stats = z.DecodeStats()
    out = stats.decode(z.InfoSet, json.dumps({"schema": z.InfoSet.SCHEMA, **obj}))
    assert stats.rejected.get("internal", 0) == 0
    if out is not None:
        assert math.isfinite(out.p_m) and 0 <= out.queue_j <= 2


@pytest.mark.parametrize(
    ("payload", "cls", "message"),
    [
        (_mutated(BATCH, poses=[json.loads(z.encode(POSE)), json.loads(z.encode(POSE)) | {"x_m": "1"}]), z.PoseBatch,
         "PoseBatch.poses[1].x_m must be a number, got str"),
        (_mutated(BATCH, poses=[{"car_id": "a"}]), z.PoseBatch, "PoseBatch.poses[0]: missing field 't_capture_s'"),
        (_mutated(TELEM, counters={"crc": 1, "cobs": "x"}), z.CarTelemetry,
         "CarTelemetry.counters.cobs must be an integer, got str"),
        (_mutated(QUEUE, entries=[json.loads(json.dumps(z._encoder(z.QueueEntry)(QUEUE.entries[0]))) | {"j": 3}]),
         z.QueueSnapshot, "QueueSnapshot.entries[0].j = 3 is outside [1, 2]"),
        (_mutated(INFO, v_mps=9.5), z.InfoSet, "InfoSet.v_mps = 9.5 is outside [-2.0, 2.0]"),
        (_mutated(DIGEST, infos=[json.loads(z.encode(INFO)), json.loads(z.encode(INFO)) | {"lane": 99}]),
         z.InfoDigest, "InfoDigest.infos[1].lane = 99 is outside [0, 16]"),
    ],
)
def test_that_a_rejection_names_the_field_where_it_is_nested(payload, cls, message) -> None:
    """The decoder collects the field's path only on failure; the message still names it fully."""
    with pytest.raises(z.PayloadError) as err:
        z.decode(cls, payload)
    assert str(err.value).endswith(message)


def test_that_encode_refuses_nan() -> None:
    with pytest.raises(ValueError):
        z.encode(z.Pose("a", 0.0, float("nan"), 0.0, 0.0))


def test_key_expressions_and_car_ids() -> None:
    assert z.key_pose("c1") == "udssc/v1/pose/c1"
    assert z.key_fleet_cmd(None) == "udssc/v1/fleet/cmd/all"
    for key in (z.key_pose("c1"), z.key_info("c1"), z.key_telemetry("c1"), z.key_liveliness("c1"),
                z.key_sim_pose_input("c1")):
        assert z.car_id_from_key(key) == "c1"
    assert z.valid_car_id("car_07") and not z.valid_car_id("car/7") and not z.valid_car_id("")


@pytest.mark.parametrize("payload", SAMPLES, ids=lambda p: type(p).__name__)
def test_that_the_compiled_encoder_writes_the_field_order_and_json_of_the_dataclass(payload) -> None:
    """The per-type encoder (built for speed) against the dataclass read field by field."""
    def generic(v):
        if z.is_dataclass(v):
            return {f.name: generic(getattr(v, f.name)) for f in z.fields(v)}
        if isinstance(v, tuple | list):
            return [generic(x) for x in v]
        if isinstance(v, dict):
            return {k: generic(x) for k, x in v.items()}
        return v

    expected = json.dumps({"schema": type(payload).SCHEMA, **generic(payload)}, separators=(",", ":")).encode()
    # the same JSON, field order included (orjson writes it: its floats may be spelled otherwise, 1e-5)
    assert json.dumps(json.loads(z.encode(payload)), separators=(",", ":")).encode() == expected


def test_that_encode_refuses_infinity_and_writes_none_as_null() -> None:
    """orjson writes NaN and infinity as null: a null in its text sends the payload through the
    json module, which refuses them, and writes a None as null."""
    for bad in (math.inf, -math.inf, math.nan):
        with pytest.raises(ValueError):
            z.encode(z.InfoSet("car3", 3.0, "main", 0, "merge1", "control", bad, 0.2, 2, 1, 1.0, 6.0, 8.0, True))
    event = z.SafetyEvent("near_miss", 1, "a", "b", None)  # type: ignore[arg-type]
    assert json.loads(z.encode(event))["distance_m"] is None


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(car=st.text(max_size=8), reason=st.text(max_size=12), t=st.floats(allow_nan=False, allow_infinity=False),
       count=st.integers(min_value=-(2**80), max_value=2**80))
def test_that_the_fast_encoder_writes_what_the_json_module_writes(car, reason, t, count) -> None:
    """Whatever orjson writes or refuses (lone surrogates, integers past 64 bits, any float),
    the text means what the json module's text means, in the same field order."""
    for payload in (z.FleetCommand("estop", t, reason, car, count), z.SafetyEvent("near_miss", count, car, reason, t)):
        data = {"schema": type(payload).SCHEMA, **z._encoder(type(payload))(payload)}
        got = json.loads(z.encode(payload))
        assert got == json.loads(json.dumps(data, allow_nan=False)) and list(got) == list(data)


def test_that_a_decoded_payload_has_its_defaults_and_stays_frozen() -> None:
    """The decoder fills instances without their __init__: omitted fields get the dataclass's
    defaults (a fresh container each time), and the instance is as immutable as a constructed one."""
    import dataclasses

    data = json.loads(z.encode(TELEM))
    for optional in ("counters", "fw_expected_build_id"):
        data.pop(optional, None)
    a, b = (z.decode(z.CarTelemetry, json.dumps(data)) for _ in range(2))
    assert a == dataclasses.replace(TELEM, counters={}) and a.counters is not b.counters
    info = json.loads(z.encode(INFO))
    for optional in ("p_ref_m", "v_ref_mps", "u_ref_mps2", "controller"):
        del info[optional]
    assert z.decode(z.InfoSet, json.dumps(info)) == INFO  # INFO was built with the defaults
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.x_m = 1.0  # type: ignore[misc]


def test_that_what_the_fast_parser_refuses_is_judged_as_the_json_module_judges_it() -> None:
    """decode parses with orjson and falls back to the json module for what orjson refuses: a lone
    surrogate is a string, NaN is named (not_finite), broken UTF-8 is not JSON. An integer past 64
    bits is read as a float by orjson, so it is refused as one (no field holds such a number)."""
    for payload, cls in ((_mutated(QUEUE, seq=2**70), z.QueueSnapshot), (_mutated(INFO, queue_i=2**70), z.InfoSet)):
        with pytest.raises(z.PayloadError) as err:
            z.decode(cls, payload)
        assert err.value.kind == "wrong_type"
    assert z.decode(z.QueueSnapshot, _mutated(QUEUE, seq=2**62)).seq == 2**62
    surrogate = z.encode(INFO).replace(b'"car3"', b'"\\ud800"')
    assert z.decode(z.InfoSet, surrogate).car_id == "\ud800"
    for payload, kind in ((z.encode(POSE).replace(b'"x_m":0.25', b'"x_m":-Infinity'), "not_finite"),
                          (z.encode(POSE).replace(b'"car3"', b'"\\xff"').replace(b"\\\\xff", b"\xff"), "json")):
        with pytest.raises(z.PayloadError) as err:
            z.decode(z.Pose, payload)
        assert err.value.kind == kind

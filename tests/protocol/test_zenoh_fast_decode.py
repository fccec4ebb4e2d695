"""The generated fast decoder (protocol.zenoh_v1._fast) against the strict converters: on valid
payloads and on payloads with one field mutated (a wrong type, a value out of range or not finite,
a missing or unknown field, a nested entry broken), it returns either the strict path's object or
None (and then decode() gives the strict path's object or its error), never anything else."""

from __future__ import annotations

import json
import math
from typing import Any

import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import zenoh_v1 as z

SAMPLES: list[Any] = [
    z.Pose("m1", 1.5, 0.25, -0.5, 3.14159, valid=False, flags=("jump",), t_publish_s=1.52),
    z.InfoSet("m2", 2.0, "main", 0, "merge1", "control", 0.4, 0.3, 2, 1, 1.0, 5.0, 6.0, feasible=False,
              p_ref_m=0.41, v_ref_mps=0.29, u_ref_mps2=-0.1, controller="optimal"),
    z.QueueSnapshot("merge1", 3.0, 7, (z.QueueEntry("m1", 1, 1, "main", 1.0),
                                       z.QueueEntry("s1", 2, 2, "secondary", 1.5))),
    z.FleetCommand("estop", 4.0, "operator"),
]
SAMPLES.append(z.InfoDigest(5.0, 0.5, (SAMPLES[1], SAMPLES[1])))

ODD_VALUES = [None, True, False, 0, 1, -1, 10**6, 2**70, 0.5, -0.0, 1e300, -1e300, "", "x", "x" * 257, [], [1], {},
              {"a": 1}, "main", "control", 1.0, 2.5, -3.0, 20000]


def strict(cls: type, data: Any) -> tuple[str, Any]:
    """What the strict path alone makes of ``data``: ("ok", object) or ("error", kind)."""
    try:
        return "ok", z._from_dict(cls, data)
    except z._Invalid as exc:
        return "error", exc.kind


def mutate(data: dict, name: str, how: int, value: Any) -> dict:
    out = json.loads(json.dumps(data))
    if how == 0:
        out[name] = value
    elif how == 1:
        out.pop(name, None)
    elif how == 2:
        out["unknown_" + name] = value
    else:  # inside a nested list of payloads (queue entries, digest infos)
        nested = next((v for v in out.values() if isinstance(v, list) and v and isinstance(v[0], dict)), None)
        if nested is not None:
            nested[0][next(iter(nested[0]))] = value
    return out


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_that_a_valid_payload_decodes_on_the_fast_path_to_the_strict_paths_object(msg: Any) -> None:
    data = orjson.loads(z.encode(msg))
    assert z._fast(type(msg))(data) == msg == strict(type(msg), data)[1]
    assert z.decode(type(msg), z.encode(msg)) == msg


@settings(max_examples=400, deadline=None)
@given(k=st.integers(0, len(SAMPLES) - 1), field_index=st.integers(0, 40), how=st.integers(0, 3),
       value=st.one_of(st.sampled_from(ODD_VALUES), st.floats(allow_nan=True, allow_infinity=True),
                       st.integers(-(2**65), 2**65), st.text(max_size=3)))
def test_that_the_fast_path_never_accepts_what_the_strict_path_refuses(k: int, field_index: int, how: int,
                                                                        value: Any) -> None:
    msg = SAMPLES[k]
    cls = type(msg)
    data = json.loads(z.encode(msg))
    names = [n for n in data if n != "schema"]
    data = mutate(data, names[field_index % len(names)], how, value)
    payload = json.dumps(data, allow_nan=True).encode()
    try:
        parsed = z._loads(payload)  # what decode() checks (orjson: an integer past 64 bits is a float)
    except z.PayloadError:
        parsed = None
    try:
        decoded: tuple[str, Any] = "ok", z.decode(cls, payload)
    except z.PayloadError as exc:
        decoded = "error", exc.kind
    if parsed is None:  # NaN or infinity in the JSON text: refused before any field is looked at
        assert decoded == ("error", "not_finite")
        return
    got = z._fast(cls)(parsed)
    verdict, want = strict(cls, parsed)
    if got is not None:
        assert verdict == "ok" and got == want
        for name in z._plan(cls).known - {"schema"}:
            a, b = getattr(got, name), getattr(want, name)
            assert type(a) is type(b) and (a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)))
    # decode(): the strict path's object, or its error kind
    assert decoded == (("ok", want) if verdict == "ok" else ("error", want))

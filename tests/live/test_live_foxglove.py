"""The Foxglove live view through a real router: a Foxglove WebSocket client (the ``websockets``
package) reads serverInfo and the advertisement, subscribes, and decodes the scene messages with
the schema each channel advertises, while a client publishes real contract messages."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
from typing import Any

import pytest
import websockets
from live_helpers import CITY, ZONE, Publisher, decode_proto, info_for, station_pose, telemetry_for

from mainframe.live import LiveView, LiveViewError
from mainframe.scene import CAR_SIZE_M, TOPIC_CARS, TOPIC_MAP, TOPIC_TF, TOPIC_ZONES, topic_speed
from protocol import zenoh_v1 as z

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's name since 0.x; same protocol
MESSAGE_DATA = 0x01


class FoxgloveClient:
    """The smallest Foxglove WebSocket client: advertisement, subscriptions, binary message data."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.server_info: dict = {}
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, dict] = {}
        self.received: dict[str, list[tuple[dict, Any]]] = {}  # topic -> messages not yet asked for

    async def handshake(self, want_topics: set[str]) -> None:
        while not want_topics <= {c["topic"] for c in self.channels.values()}:
            msg = await self.ws.recv()
            if isinstance(msg, str):
                self._control(json.loads(msg))

    def _control(self, m: dict) -> None:
        if m["op"] == "serverInfo":
            self.server_info = m
        elif m["op"] == "advertise":
            self.channels.update({c["id"]: c for c in m["channels"]})

    async def subscribe(self, topics: set[str]) -> None:
        new = [c for c in self.channels.values() if c["topic"] in topics
               and c["id"] not in {s["id"] for s in self.subs.values()}]
        subs = [{"id": len(self.subs) + k + 1, "channelId": c["id"]} for k, c in enumerate(new)]
        self.subs.update({s["id"]: c for s, c in zip(subs, new, strict=True)})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def next_message(self, topic: str, pred: Any = None) -> tuple[dict, Any]:
        """The first message on ``topic`` (decoded per its channel's encoding) for which ``pred``
        holds; messages of other topics that arrive meanwhile are kept for later calls."""
        while True:
            pending = self.received.get(topic, [])
            while pending:
                ch, decoded = pending.pop(0)
                if pred is None or pred(decoded):
                    return ch, decoded
            msg = await self.ws.recv()
            if isinstance(msg, str):
                self._control(json.loads(msg))
                continue
            op, sub_id, _log_ns = struct.unpack_from("<BIQ", msg)
            assert op == MESSAGE_DATA
            ch = self.subs[sub_id]
            payload = msg[13:]
            if ch["encoding"] == "protobuf":
                assert ch["schemaEncoding"] == "protobuf"
                decoded = decode_proto(base64.b64decode(ch["schema"]), ch["schemaName"], payload)
            else:
                assert ch["encoding"] == "json"
                decoded = json.loads(payload)
            self.received.setdefault(ch["topic"], []).append((ch, decoded))


def _publish_city(pub: Publisher, t: float) -> None:
    pub.put(z.key_pose("m1"), station_pose("m1", "main", 0.5, t))
    pub.put(z.key_info("m1"), info_for("m1", "main", 0.5, t, queue_i=1, queue_j=1, t_m_s=t + 3.0))
    pub.put(z.key_telemetry("m1"), telemetry_for("m1", t))
    pub.put(z.key_queue(ZONE.id), z.QueueSnapshot(ZONE.id, t, 1, (z.QueueEntry("m1", 1, 1, "main", 1.0),)))


@pytest.mark.parametrize("on", ["router", "client"])
def test_foxglove_client_sees_the_city(on: str, router: tuple[Any, str], client: Any, pub: Publisher) -> None:
    """On the router's own session (``udssc mainframe --foxglove``) and on a client session
    (``udssc sim merge --foxglove``)."""
    session = router[0] if on == "router" else client
    with LiveView(session, CITY, port=0, scene_hz=20.0) as view:
        async def run() -> dict[str, Any]:
            async with websockets.connect(view.url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
                fg = FoxgloveClient(ws)
                await fg.handshake({TOPIC_MAP, TOPIC_CARS, TOPIC_ZONES, TOPIC_TF})
                assert ws.subprotocol in SUBPROTOCOLS and fg.server_info["name"] == "udssc"
                schemas = {c["topic"]: (c["encoding"], c["schemaName"]) for c in fg.channels.values()}
                assert schemas[TOPIC_MAP] == schemas[TOPIC_CARS] == schemas[TOPIC_ZONES] == \
                    ("protobuf", "foxglove.SceneUpdate")
                assert schemas[TOPIC_TF] == ("protobuf", "foxglove.FrameTransforms")
                await fg.subscribe({TOPIC_MAP, TOPIC_CARS, TOPIC_ZONES, TOPIC_TF})
                got: dict[str, Any] = {}
                _, got["map"] = await fg.next_message(TOPIC_MAP)  # resent to a new subscriber
                pub.put(z.key_telemetry("m9"), b"\xff not json")  # counted, never a crash
                _publish_city(pub, 10.0)
                _, got["cars"] = await fg.next_message(TOPIC_CARS, lambda m: any(e.id == "car/m1" for e in m.entities))
                _, got["tf"] = await fg.next_message(TOPIC_TF, lambda m: any(t.child_frame_id == "car/m1"
                                                                          for t in m.transforms))
                _, got["zones"] = await fg.next_message(TOPIC_ZONES, lambda m: any(
                    "1. m1" in t.text for e in m.entities for t in e.texts))
                await fg.handshake({topic_speed("m1")})  # advertised with the first InfoSet
                ch = next(c for c in fg.channels.values() if c["topic"] == topic_speed("m1"))
                assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == ("json", "udssc.speed/1",
                                                                                     "jsonschema")
                await fg.subscribe({topic_speed("m1")})
                pub.put(z.key_info("m1"), info_for("m1", "main", 0.52, 10.1, v_ref_mps=0.19))
                _, got["speed"] = await fg.next_message(topic_speed("m1"), lambda m: m["t_s"] == 10.1)
                return got

        got = asyncio.run(asyncio.wait_for(run(), 30.0))
    assert {e.id for e in got["map"].entities} >= {"road/main", "road/secondary", f"zone/{ZONE.id}"}
    car = next(e for e in got["cars"].entities if e.id == "car/m1")
    assert car.frame_id == "car/m1" and (car.cubes[0].size.x, car.cubes[0].size.y, car.cubes[0].size.z) == \
        pytest.approx(CAR_SIZE_M)
    assert car.texts[0].text.startswith("m1 (1, 1) t_m 13.00 s")
    tf = next(t for t in got["tf"].transforms if t.child_frame_id == "car/m1")
    pose = station_pose("m1", "main", 0.5, 10.0)
    assert (tf.parent_frame_id, tf.translation.x, tf.translation.y) == ("city", pytest.approx(pose.x_m),
                                                                       pytest.approx(pose.y_m))
    assert got["speed"]["v_ref_mps"] == 0.19
    assert view.stats.rejected["json"] == 1


def test_live_view_refuses_a_port_in_use(client: Any) -> None:
    with LiveView(client, CITY, port=0) as first, pytest.raises(LiveViewError, match="cannot serve"):
        LiveView(client, CITY, port=first.port).start()

"""Live view in Foxglove: the city as a 3D scene over the Foxglove WebSocket protocol.

:class:`LiveView` takes any open Zenoh session -- the mainframe's router session or a client of
it (the simulator's) -- and subscribes to ``udssc/v1/**`` itself, so it needs nothing of the
mainframe's internals. Open the address it prints (``ws://127.0.0.1:8765/?token=…``) in Foxglove
(Open connection -> Foxglove WebSocket) and import ``mainframe/foxglove/udssc-layout.json``.

The server is this module's own (the ``websockets`` package; the Foxglove SDK supplies the
well-known schemas): the SDK's server lets every client in, and a WebSocket is the one request
any web page may open to any address, so any site the operator visits could stream every car's
pose (which the ACL denies to the cars themselves). Here every handshake is checked first
(:mod:`mainframe.web.access`): the Host header must name an address the view listens on (no DNS
rebinding), a browser's Origin must be the Foxglove web app's (or one given in ``origins``;
desktop clients send none), and with a ``token`` the URL must carry ``?token=TOKEN`` (or an
``Authorization: Bearer`` header). Off loopback the view needs a token and TLS (``wss://``, the
mainframe's certificate), so ``--foxglove 0.0.0.0:PORT`` never hands the fleet to the Wi-Fi. A
refused handshake gets 401/403 with the reason, and is counted in :attr:`LiveView.refusals`.

It speaks the protocol's subset a read-only viewer needs (``foxglove.sdk.v1``, the same as
``foxglove.websocket.v1``): ``serverInfo`` with no capabilities, ``advertise`` of every channel,
``subscribe``/``unsubscribe``, and binary message data; anything else a client sends is answered
with an error ``status``. A client that reads slowly loses its oldest data messages (at most
``backlog`` wait per client), never the control messages.

Cost is bounded by the number of cars, not by the traffic: the Zenoh callback only keeps the
newest sample of each key (a viewer needs no 100 Hz of poses; the speed plots get one sample per
car and tick) and every safety event and fleet command; the server's thread decodes them at
``scene_hz`` (default 20 Hz) and sends what changed (:class:`mainframe.scene.SceneFeed`), and
nothing is built while no Foxglove client is subscribed. A recording keeps every InfoSet's speed
sample. Bad payloads are counted in :attr:`LiveView.stats` (a DecodeStats), never raised.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import json
import logging
import socket
import ssl
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from mainframe.scene import (
    FRAME_CITY,
    TOPIC_CARS,
    TOPIC_MAP,
    TOPIC_TF,
    TOPIC_ZONES,
    SampleBuffer,
    SceneFeed,
    SceneMessage,
    city_bounds,
    topic_speed,
)
from mainframe.web.access import (
    AccessError,
    Gate,
    allowed_hosts,
    bearer,
    check_token_text,
    is_loopback,
    load_tls,
    require_tls_off_loopback,
)
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap, load_map

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
LAYOUT_PATH = Path(__file__).parent / "foxglove" / "udssc-layout.json"
DEMO_CARS = ("m1", "m2", "m3", "m4", "m5", "s1", "s2", "s3", "s4", "s5")  # `make demo`'s cars
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # one protocol, renamed by the SDK
FOXGLOVE_APP_ORIGINS = ("https://app.foxglove.dev",)  # the Foxglove web app; the desktop app sends no Origin
MESSAGE_DATA = 0x01
_BINARY_SCHEMAS = ("protobuf", "flatbuffer")  # sent base64 in an advertisement; other schemas as text


class LiveViewError(RuntimeError):
    """The live view cannot serve as asked (the port is taken, a LAN address without TLS or token)."""


def parse_host_port(text: str, default_host: str = DEFAULT_HOST) -> tuple[str, int]:
    """``[HOST:]PORT`` (``8765``, ``0.0.0.0:8765``, ``[::1]:8765``) -> (host, port); ValueError otherwise."""
    host, sep, port_s = str(text).rpartition(":")
    if not sep:
        host, port_s = default_host, str(text)
    host = host.strip("[]") or default_host
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be 0..65535, got {port}")
    return host, port


@dataclass(eq=False)
class _Channel:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: str  # as advertised: base64 for binary schemas

    def advert(self) -> dict[str, Any]:
        return {"id": self.id, "topic": self.topic, "encoding": self.encoding, "schemaName": self.schema_name,
                "schemaEncoding": self.schema_encoding, "schema": self.schema}


@dataclass(eq=False)
class _Client:
    ws: Any
    backlog: int
    subs: dict[int, int] = field(default_factory=dict)  # subscription id -> channel id
    by_channel: dict[int, int] = field(default_factory=dict)  # channel id -> subscription id
    control: collections.deque[str] = field(default_factory=collections.deque)
    data: collections.deque[bytes] = field(init=False)
    wake: asyncio.Event = field(default_factory=asyncio.Event)

    def __post_init__(self) -> None:
        self.data = collections.deque(maxlen=self.backlog)  # a slow reader loses its oldest data

    def send_control(self, op: str, **body: Any) -> None:
        self.control.append(json.dumps({"op": op, **body}, separators=(",", ":")))
        self.wake.set()


class LiveView:
    """The Foxglove WebSocket server of one city, fed from a Zenoh session.

    ::

        with LiveView(session, city, port=8765) as view:   # session: the router's or a client's
            print(view.url)
        print(view.stats.ok, view.stats.rejected)
        LiveView(session, city, host="192.168.1.10", token=secret,
                 tls_cert="pki/mainframe.pem", tls_key="pki/mainframe.key")  # the LAN: token and TLS
    """

    def __init__(self, session: Any, city: CityMap, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 token: str | None = None, tls_cert: str | Path | None = None, tls_key: str | Path | None = None,
                 origins: tuple[str, ...] = FOXGLOVE_APP_ORIGINS, extra_hosts: tuple[str, ...] = (),
                 scene_hz: float = 20.0, name: str = "udssc", key_expr: str = z.KEY_ALL, backlog: int = 1024,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        if not scene_hz > 0:
            raise ValueError(f"scene_hz must be > 0, got {scene_hz}")
        try:
            self.token = check_token_text(token) if token is not None else None
            self._tls = load_tls(tls_cert, tls_key, "the Foxglove live view")
            require_tls_off_loopback(host, self._tls, "the Foxglove live view", "--web-cert FILE --web-key FILE")
        except AccessError as exc:
            raise LiveViewError(str(exc)) from None
        if self.token is None and not is_loopback(host):
            raise LiveViewError(f"refusing to serve the Foxglove live view on {host!r} without a token: anyone on "
                                "the network could stream the fleet (give a token, or bind 127.0.0.1)")
        self._tls_files = (str(tls_cert), str(tls_key)) if self._tls is not None else None
        self.scheme = "wss" if self._tls is not None else "ws"
        self._hosts = allowed_hosts(host, self._tls[0] if self._tls else None, extra_hosts)
        self.gate = Gate("Foxglove live view", scheme=self.scheme, hosts=self._hosts, port=port, token=self.token,
                         origins=origins, allow_own_origin=False)
        self.session = session
        self.city = city
        self.host = host
        self._port = port
        self.name = name
        self.key_expr = key_expr
        self.scene_hz = scene_hz
        self.backlog = backlog
        self._clock_ns = clock_ns
        # transforms at the scene rate too: the callback keeps one pose per car and tick
        self.feed = SceneFeed(city, scene_hz=scene_hz, tf_hz=scene_hz)
        self._buffer = SampleBuffer(clock_ns, keep_events=1000)
        self._resend = True
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._sub: Any = None
        self._start_error: BaseException | None = None
        self._channels: dict[str, _Channel] = {}
        self._clients: set[_Client] = set()
        self._session_id = str(time.time_ns() // 1_000_000)
        self.sent = 0  # messages handed to the server
        self.ticks = 0

    @property
    def stats(self) -> z.DecodeStats:
        """Decoding of every sample the view used (rejections by kind)."""
        return self.feed.stats

    @property
    def refusals(self) -> dict[str, int]:
        """Handshakes refused so far, by reason (host, origin, token)."""
        return dict(self.gate.refusals)

    @property
    def port(self) -> int:
        """The port the server listens on (the real one when constructed with port 0)."""
        return self._sock.getsockname()[1] if self._sock is not None else self._port

    @property
    def url(self) -> str:
        """The address to open in Foxglove (with the token, if one is needed)."""
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            named = sorted(h for h in self._hosts if not is_loopback(h))
            host = named[0] if named else "localhost"
        host = f"[{host}]" if ":" in host else host
        return f"{self.scheme}://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    @property
    def clients(self) -> int:
        """Foxglove clients connected now."""
        return len(self._clients)

    def start(self) -> LiveView:
        """Bind the port (LiveViewError if taken), start the server's thread and the Zenoh subscriber."""
        from foxglove.messages import FrameTransforms, SceneUpdate

        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self._port))
        except OSError as exc:
            sock.close()
            raise LiveViewError(f"cannot serve the Foxglove live view on {self.host}:{self._port}: "
                                f"{exc.strerror}") from None
        sock.listen(64)
        sock.setblocking(False)
        self._sock = sock
        self.gate.port = self.port
        # advertised before any data, so a viewer can subscribe at once (speed channels: per car, on first use)
        for topic, cls in ((TOPIC_MAP, SceneUpdate), (TOPIC_CARS, SceneUpdate), (TOPIC_ZONES, SceneUpdate),
                           (TOPIC_TF, FrameTransforms)):
            schema = cls.get_schema()
            self._channel(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf")
        self._stop.clear()
        self._ready.clear()
        self._thread = threading.Thread(target=self._thread_main, name="live-view", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._start_error is not None or not self._ready.is_set():
            err = self._start_error
            self.stop()
            raise LiveViewError(f"the Foxglove live view did not start on {self.host}:{self._port}: {err}")
        self._sub = self.session.declare_subscriber(self.key_expr, self._buffer.on_sample)
        log.info("Foxglove live view on %s", self.url.split("?")[0])
        return self

    def stop(self) -> None:
        """Undeclare the subscriber, close every client and the server; idempotent."""
        self._stop.set()
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # the session may be closed already
                log.debug("live view: subscriber already gone", exc_info=True)
            self._sub = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._channels.clear()

    def __enter__(self) -> LiveView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ the server (its own thread and loop)

    def _thread_main(self) -> None:
        try:
            asyncio.run(self._serve())
        except Exception as exc:  # a start-up failure (TLS files): start() reports it
            self._start_error = exc
            self._ready.set()
            log.debug("live view: server ended", exc_info=True)

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        ctx = None
        if self._tls_files is not None:
            ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            ctx.load_cert_chain(*self._tls_files)
        async with serve(self._handle, sock=self._sock, ssl=ctx, process_request=self._check_handshake,
                         subprotocols=list(SUBPROTOCOLS), max_size=1 << 20, compression=None,
                         ping_interval=5.0, ping_timeout=10.0, close_timeout=1.0, server_header=None) as server:
            self._ready.set()
            period = 1.0 / self.scene_hz
            while not self._stop.is_set():
                await asyncio.sleep(period)
                try:
                    self.tick()
                except Exception:  # the view must outlive any sample and any client
                    log.exception("live view: tick failed")
            for c in list(self._clients):
                await c.ws.close(1001, "server stopping")
            server.close()

    def _check_handshake(self, connection: Any, request: Any) -> Any:
        """Refuse a handshake whose Host, Origin or token is wrong (before any data is sent)."""
        headers = request.headers
        refusal: tuple[int, str, str] | None = None
        err = self.gate.host_error(headers.get("Host"))
        if err is not None:
            refusal = (403, "host", err)
        elif (err := self.gate.origin_error(headers.get("Origin"))) is not None:
            refusal = (403, "origin", err)
        else:
            given = bearer(headers.get("Authorization"))
            if given is None:
                given = (parse_qs(urlsplit(request.path).query).get("token") or [None])[0]
            if not self.gate.token_ok(given):
                refusal = (401, "token", "missing or wrong token: open the address `udssc mainframe --foxglove` "
                                         "printed (…/?token=…)")
        if refusal is None:
            return None
        status, reason, detail = refusal
        peer = connection.remote_address
        self.gate.refuse(reason, detail, f"a handshake from {peer[0] if peer else '?'}")
        return connection.respond(status, detail + "\n")

    async def _handle(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        client = _Client(ws, self.backlog)
        self._clients.add(client)
        client.send_control("serverInfo", name=self.name, capabilities=[], metadata={"fg-library": "udssc"},
                            sessionId=self._session_id)
        client.send_control("advertise", channels=[ch.advert() for ch in self._channels.values()])
        writer = asyncio.create_task(self._writer(client))
        try:
            async for msg in ws:
                if isinstance(msg, bytes):
                    client.send_control("status", level=2, message="this server is read-only: clients cannot "
                                                                     "publish")
                    continue
                self._on_control(client, msg)
        except ConnectionClosed:
            pass
        finally:
            self._clients.discard(client)
            writer.cancel()

    def _on_control(self, client: _Client, text: str) -> None:
        try:
            m = json.loads(text)
            op = m["op"]
        except (ValueError, TypeError, KeyError):
            client.send_control("status", level=2, message="invalid message: expected JSON with an op")
            return
        by_id = {ch.id: ch for ch in self._channels.values()}
        try:
            if op == "subscribe":
                for sub in m["subscriptions"]:
                    sid, cid = int(sub["id"]), int(sub["channelId"])
                    if cid not in by_id or sid in client.subs or cid in client.by_channel:
                        client.send_control("status", level=1, message=f"subscription {sid} to channel {cid} "
                                                                       "refused (unknown channel or id in use)")
                        continue
                    client.subs[sid], client.by_channel[cid] = cid, sid
                self._resend = True  # a new subscriber gets the map and every car at once
            elif op == "unsubscribe":
                for sid in m["subscriptionIds"]:
                    cid = client.subs.pop(int(sid), None)
                    if cid is not None:
                        client.by_channel.pop(cid, None)
            else:
                client.send_control("status", level=2, message=f"unsupported op {op!r} (a read-only viewer: "
                                                               "subscribe and unsubscribe only)")
        except (KeyError, TypeError, ValueError) as exc:
            client.send_control("status", level=2, message=f"invalid {op}: {exc}")

    async def _writer(self, client: _Client) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                await client.wake.wait()
                client.wake.clear()
                while client.control or client.data:
                    if len(client.control) > self.backlog:  # it reads nothing: let it go
                        await client.ws.close(1008, "too slow")
                        return
                    await client.ws.send(client.control.popleft() if client.control else client.data.popleft())
        except ConnectionClosed:
            return

    # ------------------------------------------------------------------ inside

    def tick(self) -> int:
        """Decode what arrived since the last tick and send what is due; returns messages sent."""
        items = self._buffer.take()
        self.ticks += 1
        out: list[SceneMessage] = []
        for key, data, t_ns in items:
            out += self.feed.ingest(key, data, t_ns)
        watched = any(c.subs for c in self._clients)
        if not watched:
            self._resend = True  # nobody watches: build nothing, send everything to the next viewer
            for m in out:  # but advertise new channels (a car's speed), so a viewer can subscribe
                self._channel(m.topic, m.schema_name, m.schema_encoding, m.schema_data, m.message_encoding)
            return 0
        force, self._resend = self._resend, False
        out += self.feed.due(self._clock_ns(), force=force)
        for m in out:
            self._log(m)
        return len(out)

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                 message_encoding: str) -> _Channel:
        ch = self._channels.get(topic)
        if ch is None:
            schema = (base64.b64encode(schema_data).decode() if schema_encoding in _BINARY_SCHEMAS
                      else schema_data.decode("utf-8"))
            ch = self._channels[topic] = _Channel(len(self._channels) + 1, topic, message_encoding, schema_name,
                                                  schema_encoding, schema)
            for c in self._clients:
                c.send_control("advertise", channels=[ch.advert()])
        return ch

    def _log(self, m: SceneMessage) -> None:
        ch = self._channel(m.topic, m.schema_name, m.schema_encoding, m.schema_data, m.message_encoding)
        now = self._clock_ns()
        for c in self._clients:
            sid = c.by_channel.get(ch.id)
            if sid is not None:
                c.data.append(struct.pack("<BIQ", MESSAGE_DATA, sid, now) + m.data)
                c.wake.set()
        self.sent += 1


# ---------------------------------------------------------------------------- layout


def foxglove_layout(city: CityMap, car_ids: tuple[str, ...] = DEMO_CARS) -> dict[str, Any]:
    """A Foxglove layout (the app's "Import from file" format): the 3D scene seen from above the
    city, and plots of every car's speed and reference speed (cars named in ``car_ids``)."""
    x0, y0, x1, y1 = city_bounds(city)
    cx, cy = round((x0 + x1) / 2, 3), round((y0 + y1) / 2, 3)
    three_d = {
        "cameraState": {"perspective": False, "distance": round(1.3 * max(x1 - x0, y1 - y0), 2), "phi": 0.0,
                        "thetaOffset": 0.0, "targetOffset": [cx, cy, 0.0], "target": [0, 0, 0],
                        "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.01, "far": 1000},
        "followMode": "follow-none", "followTf": FRAME_CITY,
        "scene": {"labelScaleFactor": 1, "transforms": {"visible": False}},
        "transforms": {},
        "topics": {t: {"visible": True} for t in (TOPIC_MAP, TOPIC_ZONES, TOPIC_CARS)},
        "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": FRAME_CITY, "size": 6,
                            "divisions": 30, "lineWidth": 1, "color": "#ffffff22", "position": [cx, cy, -0.01],
                            "rotation": [0, 0, 0], "order": 1}},
    }

    def plot(ids: list[str], title: str) -> dict[str, Any]:
        paths = []
        for cid in ids:
            paths.append({"value": f"{topic_speed(cid)}.v_mps", "enabled": True, "timestampMethod": "receiveTime",
                          "label": f"{cid} v"})
            paths.append({"value": f"{topic_speed(cid)}.v_ref_mps", "enabled": True,
                          "timestampMethod": "receiveTime", "label": f"{cid} v_ref", "lineStyle": "dashed"})
        return {"title": title, "paths": paths, "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
                "legendDisplay": "floating", "isSynced": True, "xAxisVal": "timestamp", "followingViewWidth": 30,
                "minYValue": 0, "maxYValue": 0.4, "sidebarDimension": 240}

    roads = sorted({cid[0] for cid in car_ids})
    plots = {f"Plot!speed-{r}": plot([c for c in car_ids if c[0] == r], f"speed, cars {r}*")
             for r in roads}
    keys = list(plots)
    right: Any = keys[0] if len(keys) == 1 else {"first": keys[0], "second": keys[1] if len(keys) == 2 else
                                                  {"first": keys[1], "second": keys[2], "direction": "column"},
                                                  "direction": "column"}
    return {
        "configById": {"3D!udssc-city": three_d, **plots},
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {"first": "3D!udssc-city", "second": right, "direction": "row", "splitPercentage": 62},
    }


def layout_text(city: CityMap, car_ids: tuple[str, ...] = DEMO_CARS) -> str:
    return json.dumps(foxglove_layout(city, car_ids), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``python -m mainframe.live --layout [FILE] [--cars ...]``: (re)write the shipped layout file."""
    ap = argparse.ArgumentParser(prog="python -m mainframe.live", description=main.__doc__)
    ap.add_argument("--layout", nargs="?", const=str(LAYOUT_PATH), required=True, help="write the layout JSON")
    ap.add_argument("--map", default="merge")
    ap.add_argument("--cars", nargs="+", default=list(DEMO_CARS))
    args = ap.parse_args(argv)
    Path(args.layout).parent.mkdir(parents=True, exist_ok=True)
    Path(args.layout).write_text(layout_text(load_map(args.map), tuple(args.cars)))
    print(args.layout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

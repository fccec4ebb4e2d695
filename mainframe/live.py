"""Live view in Foxglove: the city as a 3D scene over the Foxglove SDK's WebSocket server.

:class:`LiveView` takes any open Zenoh session -- the mainframe's router session or a client of
it (the simulator's) -- and subscribes to ``udssc/v1/**`` itself, so it needs nothing of the
mainframe's internals. Open ``ws://HOST:PORT`` in Foxglove (Open connection -> Foxglove
WebSocket) and import ``mainframe/foxglove/udssc-layout.json``.

Cost is bounded by the number of cars, not by the traffic: the Zenoh callback only keeps the
newest sample of each key (a viewer needs no 100 Hz of poses; the speed plots get one sample per
car and tick) and every safety event and fleet command; one thread decodes them at ``scene_hz``
(default 20 Hz) and sends what changed (:class:`mainframe.scene.SceneFeed`), and nothing is
built while no Foxglove client is subscribed. A recording keeps every InfoSet's speed sample.
Bad payloads are counted in :attr:`LiveView.stats` (a DecodeStats), never raised. The server is
read-only: it advertises no capability that lets a client publish, call a service or set a
parameter.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap, load_map

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
LAYOUT_PATH = Path(__file__).parent / "foxglove" / "udssc-layout.json"
DEMO_CARS = ("m1", "m2", "m3", "m4", "m5", "s1", "s2", "s3", "s4", "s5")  # `make demo`'s cars


class LiveViewError(RuntimeError):
    """The live view cannot serve as asked (the port is taken, the host is not this machine's)."""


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


def _listener(on_subscribe: Callable[[], None]) -> Any:
    """Foxglove server callbacks (the SDK's defaults) where a new subscription asks for a full resend."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client: Any, channel: Any) -> None:
            on_subscribe()

    return Listener()


class LiveView:
    """The Foxglove WebSocket server of one city, fed from a Zenoh session.

    ::

        with LiveView(session, city, port=8765) as view:   # session: the router's or a client's
            ...
        print(view.stats.ok, view.stats.rejected)
    """

    def __init__(self, session: Any, city: CityMap, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 scene_hz: float = 20.0, name: str = "udssc", key_expr: str = z.KEY_ALL,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        if not scene_hz > 0:
            raise ValueError(f"scene_hz must be > 0, got {scene_hz}")
        self.session = session
        self.city = city
        self.host = host
        self._port = port
        self.name = name
        self.key_expr = key_expr
        self.scene_hz = scene_hz
        self._clock_ns = clock_ns
        # transforms at the scene rate too: the callback keeps one pose per car and tick
        self.feed = SceneFeed(city, scene_hz=scene_hz, tf_hz=scene_hz)
        self._buffer = SampleBuffer(clock_ns, keep_events=1000)
        self._resend = True
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._sub: Any = None
        self._ctx: Any = None
        self._channels: dict[str, Any] = {}
        self.sent = 0  # messages handed to the server
        self.ticks = 0

    @property
    def stats(self) -> z.DecodeStats:
        """Decoding of every sample the view used (rejections by kind)."""
        return self.feed.stats

    @property
    def port(self) -> int:
        """The port the server listens on (the real one when constructed with port 0)."""
        return int(self._server.port) if self._server is not None else self._port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> LiveView:
        """Start the WebSocket server, the channels and the Zenoh subscriber (raises if the port is taken)."""
        import foxglove
        from foxglove.messages import FrameTransforms, SceneUpdate

        self._ctx = foxglove.Context()
        # advertised before any data, so a viewer can subscribe at once (speed channels: per car, on first use)
        for topic, cls in ((TOPIC_MAP, SceneUpdate), (TOPIC_CARS, SceneUpdate), (TOPIC_ZONES, SceneUpdate),
                           (TOPIC_TF, FrameTransforms)):
            schema = cls.get_schema()
            self._channel(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf")
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self._port,
                                                 context=self._ctx, server_listener=_listener(self._request_resend))
        except RuntimeError as exc:  # FoxgloveError: Failed to bind port: Address already in use
            self.stop()
            raise LiveViewError(f"cannot serve the Foxglove live view on {self.host}:{self._port}: {exc}") from None
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()
        self._sub = self.session.declare_subscriber(self.key_expr, self._buffer.on_sample)
        log.info("Foxglove live view on %s", self.url)
        return self

    def stop(self) -> None:
        """Undeclare the subscriber, stop the thread and the server; idempotent."""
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
        if self._server is not None:
            self._server.stop()
            self._server = None
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()

    def __enter__(self) -> LiveView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ inside

    def _request_resend(self) -> None:
        self._resend = True

    def _run(self) -> None:
        period = 1.0 / self.scene_hz
        while not self._stop.wait(period):
            try:
                self.tick()
            except Exception:  # the view must outlive any sample and any server hiccup
                log.exception("live view: tick failed")

    def tick(self) -> int:
        """Decode what arrived since the last tick and send what is due; returns messages sent."""
        items = self._buffer.take()
        self.ticks += 1
        out: list[SceneMessage] = []
        for key, data, t_ns in items:
            out += self.feed.ingest(key, data, t_ns)
        watched = any(ch.has_sinks() for ch in self._channels.values())
        if not watched:
            self._resend = True  # nobody watches: build nothing, send everything to the next viewer
            return 0
        force, self._resend = self._resend, False
        out += self.feed.due(self._clock_ns(), force=force)
        for m in out:
            self._log(m)
        return len(out)

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                 message_encoding: str) -> Any:
        import foxglove

        ch = self._channels.get(topic)
        if ch is None:
            schema = foxglove.Schema(name=schema_name, encoding=schema_encoding, data=schema_data)
            ch = self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=message_encoding,
                                                          context=self._ctx)
        return ch

    def _log(self, m: SceneMessage) -> None:
        self._channel(m.topic, m.schema_name, m.schema_encoding, m.schema_data, m.message_encoding).log(m.data)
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

"""The operator web page: a live map of the city, the fleet, the queues, safety events, and the
start / stop / e-stop buttons.

Starlette (routing, static files, WebSocket) served by uvicorn in a thread of the caller's
process; :class:`OperatorPage` takes any open Zenoh session and subscribes to ``udssc/v1/**``
itself. The page (``static/``: plain HTML, JS and SVG, no build step) reads ``/api/map`` once and
then the state over ``/ws`` (the JSON of :meth:`mainframe.scene.CityState.to_json`, pushed at
``push_hz`` when it changed and every 2 s regardless), and reconnects by itself. Buttons POST
``/api/command``, which publishes a ``FleetCommand`` with :func:`mainframe.fleet.send_command`
(REAL_TIME priority, three repeats with one seq).

Access: bound to 127.0.0.1 by default. On any other address a bearer token is required (refused
at construction without one); with a token every ``/api`` call needs ``Authorization: Bearer
TOKEN`` and ``/ws`` the ``token`` query parameter (browsers cannot set WebSocket headers; the
access log is off so it is not written anywhere). Whatever the host, a request whose ``Origin``
is not the page's own is refused and commands must be ``application/json``: another web site
open in the operator's browser cannot press the buttons (no CSRF, no cross-site WebSocket).

Cost is bounded by the number of cars, not by the traffic: the Zenoh callback keeps only the
newest sample of each key (and every safety event and fleet command), decoded when the state is
next pushed.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from mainframe.fleet import make_command, send_command
from mainframe.scene import MODE_COLORS, CityState, SampleBuffer, decode_sample, map_json
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).parent / "static"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
COMMANDS = ("start", "stop", "estop")
HEARTBEAT_S = 2.0


class PageError(ValueError):
    """The page cannot be served as asked (a LAN address without a token, a port in use)."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable only from this machine (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to the LAN


def _hex(rgb: tuple[float, float, float]) -> str:
    return "#" + "".join(f"{round(255 * v):02x}" for v in rgb)


class OperatorPage:
    """The operator page of one city on ``http://HOST:PORT/``, fed from a Zenoh session.

    ::

        with OperatorPage(session, city, port=8080) as page:      # loopback: no token needed
            print(page.url)
        OperatorPage(session, city, host="0.0.0.0", token=secret)  # the LAN: a token or nothing
    """

    def __init__(self, session: Any, city: CityMap, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 token: str | None = None, *, push_hz: float = 10.0, key_expr: str = z.KEY_ALL,
                 send: Callable[..., str] = send_command, clock_ns: Callable[[], int] = time.time_ns) -> None:
        if token is not None and (len(token) < 16 or not token.isascii() or not token.isprintable()):
            raise PageError("the operator token must be at least 16 printable ASCII characters")
        if not is_loopback(host) and not token:
            raise PageError(f"refusing to serve the operator page on {host!r} without a token: anyone on the "
                            f"network could stop or start the cars (give a token, or bind 127.0.0.1)")
        if not push_hz > 0:
            raise PageError(f"push_hz must be > 0, got {push_hz}")
        self.session = session
        self.city = city
        self.host = host
        self._port = port
        self.token = token
        self.push_hz = push_hz
        self.key_expr = key_expr
        self._send = send
        self._clock_ns = clock_ns
        self.state = CityState(city)
        self.stats = z.DecodeStats()
        self._buffer = SampleBuffer(clock_ns, keep_events=200)
        self._snap_version = -1
        self._snap_text = ""
        self._map_text = json.dumps({**map_json(city), "modes": {k: _hex(v) for k, v in MODE_COLORS.items()}})
        self._sub: Any = None
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._stopping = False
        self.commands_sent: list[tuple[str, z.FleetCommand]] = []  # (key, command), in order

    # ------------------------------------------------------------------ lifecycle

    @property
    def port(self) -> int:
        return self._sock.getsockname()[1] if self._sock is not None else self._port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self, timeout_s: float = 10.0) -> OperatorPage:
        """Bind the port (PageError if taken), subscribe, and serve until :meth:`stop`."""
        import uvicorn

        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart may rebind at once
        try:
            sock.bind((self.host, self._port))
        except OSError as exc:
            sock.close()
            raise PageError(f"cannot serve the operator page on {self.host}:{self._port}: {exc.strerror}") from None
        sock.listen(64)
        sock.setblocking(False)
        self._sock = sock
        self._stopping = False
        self._sub = self.session.declare_subscriber(self.key_expr, self._buffer.on_sample)
        config = uvicorn.Config(self.app(), log_level="warning", access_log=False, lifespan="off",
                                timeout_graceful_shutdown=1, ws_ping_interval=5.0, ws_ping_timeout=5.0)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]}, name="operator-page",
                                        daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise PageError(f"the operator page did not start on {self.host}:{self._port}")
            time.sleep(0.01)
        log.info("operator page on %s%s", self.url, " (token required)" if self.token else "")
        return self

    def stop(self) -> None:
        """Close every page connection (the pages reconnect to the next server), stop serving; idempotent."""
        self._stopping = True
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                log.debug("operator page: subscriber already gone", exc_info=True)
            self._sub = None
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        self._server = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> OperatorPage:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ state

    def snapshot(self) -> tuple[int, str]:
        """(version, JSON text) of the state now; decodes what arrived since the last call."""
        version = self._buffer.stored
        items = self._buffer.take()
        for key, data, t_ns in items:
            msg = decode_sample(key, data, self.stats)
            if msg is not None:
                self.state.apply(msg, t_ns, key)
        if version != self._snap_version:
            body = self.state.to_json()
            body["t_ns"] = self._clock_ns()
            body["decode"] = {"ok": self.stats.ok, "rejected": dict(self.stats.rejected)}
            self._snap_version, self._snap_text = version, json.dumps(body, separators=(",", ":"))
        return self._snap_version, self._snap_text

    # ------------------------------------------------------------------ HTTP

    def _authorized(self, headers: Any, query: Any = None) -> bool:
        if not self.token:
            return True
        auth = headers.get("authorization", "")
        given = auth[7:] if auth[:7].lower() == "bearer " else (query.get("token", "") if query is not None else "")
        return hmac.compare_digest(given.encode(), self.token.encode())

    @staticmethod
    def _same_origin(headers: Any) -> bool:
        origin = headers.get("origin")
        if origin is None:
            return True  # not a browser's cross-site request (curl, the tests' client)
        return urlsplit(origin).netloc == headers.get("host", "")

    def app(self) -> Any:
        """The Starlette application (routes: /, /static, /api/map, /api/state, /api/command, /ws)."""
        from starlette.applications import Starlette
        from starlette.concurrency import run_in_threadpool
        from starlette.requests import Request
        from starlette.responses import FileResponse, JSONResponse, Response
        from starlette.routing import Mount, Route, WebSocketRoute
        from starlette.staticfiles import StaticFiles
        from starlette.websockets import WebSocket, WebSocketDisconnect

        def refuse(request: Request) -> Response | None:
            if not self._same_origin(request.headers):
                return JSONResponse({"error": "cross-origin request refused"}, status_code=403)
            if not self._authorized(request.headers):
                return JSONResponse({"error": "missing or wrong bearer token"}, status_code=401,
                                    headers={"WWW-Authenticate": "Bearer"})
            return None

        async def index(request: Request) -> Response:
            return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

        async def api_map(request: Request) -> Response:
            return refuse(request) or Response(self._map_text, media_type="application/json")

        async def api_state(request: Request) -> Response:
            return refuse(request) or Response(self.snapshot()[1], media_type="application/json")

        async def api_command(request: Request) -> Response:
            bad = refuse(request)
            if bad is not None:
                return bad
            if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
                return JSONResponse({"error": "commands are application/json"}, status_code=415)
            try:
                body = json.loads(await request.body())
                cmd, car_id = body["cmd"], body.get("car_id") or None
                if cmd not in COMMANDS:
                    raise ValueError(f"cmd must be one of {COMMANDS}")
                if car_id is not None and not (isinstance(car_id, str) and z.valid_car_id(car_id)):
                    raise ValueError(z.CAR_ID_PATTERN)
                scenario = str(body.get("scenario", ""))[:256]
            except (ValueError, KeyError, TypeError) as exc:
                return JSONResponse({"error": f"bad command: {exc}"}, status_code=400)
            command = make_command(cmd, scenario=scenario, reason="operator page")
            key = await run_in_threadpool(self._send, self.session, command, car_id)
            self.commands_sent.append((key, command))
            log.warning("operator page: %s sent to %s", cmd, key)
            return JSONResponse({"ok": True, "cmd": cmd, "key": key, "seq": command.seq})

        async def ws_state(websocket: WebSocket) -> None:
            if not self._same_origin(websocket.headers) or not self._authorized(websocket.headers,
                                                                                 websocket.query_params):
                await websocket.close(code=1008)
                return
            await websocket.accept()
            period = 1.0 / self.push_hz
            sent_version, sent_at = -1, 0.0
            try:
                while not self._stopping:
                    version, text = self.snapshot()
                    now = time.monotonic()
                    if version != sent_version or now - sent_at >= HEARTBEAT_S:
                        await websocket.send_text(text)
                        sent_version, sent_at = version, now
                    await asyncio.sleep(period)
                await websocket.close(code=1012)  # service restart: the page reconnects
            except (WebSocketDisconnect, RuntimeError, OSError):
                return

        return Starlette(routes=[
            Route("/", index),
            Route("/api/map", api_map),
            Route("/api/state", api_state),
            Route("/api/command", api_command, methods=["POST"]),
            WebSocketRoute("/ws", ws_state),
            Mount("/static", StaticFiles(directory=STATIC_DIR)),
        ])

"""Who may open the Foxglove live view, over real WebSockets on loopback and in headless Chromium:
another web site's Origin and a DNS-rebinding Host are refused before any data, a token when one
is set, and off loopback only a token over TLS (``wss://``); refusals are counted."""

from __future__ import annotations

import json
import socket
import ssl
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest
from live_helpers import CITY, Publisher, chromium, info_for, station_pose, wait_until
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from mainframe import pki
from mainframe.live import FOXGLOVE_APP_ORIGINS, SUBPROTOCOLS, LiveView, LiveViewError
from mainframe.scene import TOPIC_CARS
from protocol import zenoh_v1 as z

TOKEN = "foxglove-token-0123456789"


def _open(view: LiveView, *, host: str | None = None, origin: str | None = None, query: str = "",
          context: ssl.SSLContext | None = None) -> tuple[int, dict | None]:
    """(HTTP status, the serverInfo) of one handshake; 101 when it opened."""
    host = host or f"127.0.0.1:{view.port}"
    sock = socket.create_connection(("127.0.0.1", view.port), timeout=5)
    scheme = "wss" if context else "ws"
    try:
        with ws_connect(f"{scheme}://{host}/{query}", sock=sock, origin=origin,  # type: ignore[arg-type]
                        subprotocols=list(SUBPROTOCOLS), ssl=context, server_hostname="127.0.0.1" if context else None,
                        open_timeout=5, max_size=None) as ws:
            info = json.loads(ws.recv(timeout=5))
            return 101, info
    except InvalidStatus as exc:
        return exc.response.status_code, None


def test_another_site_and_a_rebinding_host_are_refused_before_any_data(client: Any) -> None:
    with LiveView(client, CITY, port=0) as view:
        for origin in ("http://evil.example", f"http://127.0.0.1:{view.port + 1}", "null",
                       "https://app.foxglove.dev.evil.example"):
            assert _open(view, origin=origin) == (403, None), origin
        assert _open(view, host=f"evil.example:{view.port}", origin=f"http://evil.example:{view.port}")[0] == 403
        assert _open(view, host=f"evil.example:{view.port}")[0] == 403  # a non-browser on a foreign name too
        assert view.refusals == {"origin": 4, "host": 2}
        # the Foxglove web app and a desktop client (no Origin) are served
        for origin in (*FOXGLOVE_APP_ORIGINS, None):
            status, info = _open(view, origin=origin)
            assert status == 101 and info is not None and info["op"] == "serverInfo" and info["name"] == "udssc"
        assert _open(view, host=f"localhost:{view.port}")[0] == 101


def test_with_a_token_the_url_must_carry_it(client: Any) -> None:
    with LiveView(client, CITY, port=0, token=TOKEN) as view:
        assert view.url == f"ws://127.0.0.1:{view.port}/?token={TOKEN}"
        assert _open(view)[0] == 401
        assert _open(view, query="?token=wrong-token-0123456789")[0] == 401
        assert _open(view, query=f"?token={TOKEN}")[0] == 101
        assert _open(view, origin="http://evil.example", query=f"?token={TOKEN}")[0] == 403  # both checks hold
        assert view.refusals == {"token": 2, "origin": 1}


def test_off_loopback_it_needs_a_token_and_tls(client: Any, tmp_path: Path) -> None:
    with pytest.raises(LiveViewError, match="without TLS"):
        LiveView(client, CITY, host="0.0.0.0", port=0, token=TOKEN)
    d = tmp_path / "pki"
    pki.init_ca(d)
    pki.issue(d, ["mainframe"])
    tls = {"tls_cert": d / "mainframe.pem", "tls_key": d / "mainframe.key"}
    with pytest.raises(LiveViewError, match="without a token"):
        LiveView(client, CITY, host="0.0.0.0", port=0, **tls)
    with LiveView(client, CITY, host="0.0.0.0", port=0, token=TOKEN, **tls) as view:
        assert view.url.startswith("wss://localhost:")
        ctx = ssl.create_default_context(cafile=str(d / "ca.pem"))
        assert _open(view, query=f"?token={TOKEN}", context=ctx)[0] == 101
        assert _open(view, context=ctx)[0] == 401
        with pytest.raises(Exception):  # noqa: B017 (plain ws to a TLS port: whatever the client raises)
            _open(view, query=f"?token={TOKEN}")


def test_a_read_only_server_answers_what_it_does_not_do_with_a_status(client: Any, pub: Publisher) -> None:
    with LiveView(client, CITY, port=0) as view:
        sock = socket.create_connection(("127.0.0.1", view.port), timeout=5)
        with ws_connect(f"ws://127.0.0.1:{view.port}/", sock=sock, subprotocols=list(SUBPROTOCOLS),
                        max_size=None) as ws:
            assert json.loads(ws.recv(timeout=5))["op"] == "serverInfo"
            channels = {c["topic"]: c for c in json.loads(ws.recv(timeout=5))["channels"]}
            ws.send(json.dumps({"op": "setParameters", "parameters": []}))
            status = json.loads(ws.recv(timeout=5))
            assert status["op"] == "status" and status["level"] == 2 and "unsupported op" in status["message"]
            ws.send(b"\x01\x00\x00\x00\x00")  # a client publish
            assert "read-only" in json.loads(ws.recv(timeout=5))["message"]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 999}]}))
            assert "refused" in json.loads(ws.recv(timeout=5))["message"]
            # what it does do: a subscription gets its data
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 5,
                                                                      "channelId": channels[TOPIC_CARS]["id"]}]}))
            pub.put(z.key_pose("m1"), station_pose("m1", "main", 0.5, 1.0))
            pub.put(z.key_info("m1"), info_for("m1", "main", 0.5, 1.0))

            def data_for(sub_id: int) -> bool:
                while True:
                    msg = ws.recv(timeout=5)
                    if isinstance(msg, bytes):
                        return msg[0] == 1 and int.from_bytes(msg[1:5], "little") == sub_id
                    m = json.loads(msg)
                    if m["op"] == "advertise":
                        channels.update({c["topic"]: c for c in m["channels"]})

            assert data_for(5)  # data of the new subscription, under its id


EVIL_PAGE = """<!doctype html><html><body><script>
window.results = {};
const ws = new WebSocket("ws://127.0.0.1:%(port)d/", ["foxglove.sdk.v1", "foxglove.websocket.v1"]);
ws.onmessage = (ev) => { results.ws = "got data"; };
ws.onclose = () => { results.ws = results.ws || "refused"; };
</script></body></html>"""


@pytest.fixture
def evil_site() -> Iterator[tuple[int, list[str]]]:
    body: list[str] = [""]

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # http.server's name for a GET handler
            data = body[0].encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: Any) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server.server_address[1], body
    server.shutdown()
    server.server_close()


@pytest.mark.timeout(120)
def test_in_chromium_another_site_cannot_stream_the_fleet(client: Any, evil_site: tuple[int, list[str]]) -> None:
    """The attack as it was: a web page the operator visits opens ws://127.0.0.1:8765."""
    driver = chromium(1400, 900)
    try:
        with LiveView(client, CITY, port=0) as view:  # loopback, no token (what `udssc sim merge --foxglove` runs)
            port, body = evil_site
            body[0] = EVIL_PAGE % {"port": view.port}
            driver.get(f"http://127.0.0.1:{port}/")
            results = wait_until(lambda: (r := driver.execute_script("return window.results")) and "ws" in r and r,
                                 timeout=15)
            assert results == {"ws": "refused"}
            assert view.refusals == {"origin": 1}
    finally:
        driver.quit()

"""Who may use the operator page, over real HTTP and WebSocket on loopback and in headless
Chromium: the token on loopback too, the Host check (DNS rebinding), the Origin check (another
site in the operator's browser), TLS off loopback, every refusal counted and shown."""

from __future__ import annotations

import http.client
import json
import socket
import ssl
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest
from live_helpers import CITY, chromium, wait_until
from mf_helpers import free_port
from selenium.webdriver.common.by import By
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from mainframe import pki
from mainframe.web import OperatorPage, PageError
from protocol import zenoh_v1 as z

CMD = json.dumps({"cmd": "estop"}).encode()


@pytest.fixture
def page(client: Any) -> Iterator[OperatorPage]:
    """A page on loopback whose commands are recorded instead of published (the HTTP layer is under test)."""
    sent: list = []
    p = OperatorPage(client, CITY, port=free_port(),
                     send=lambda session, cmd, car: sent.append(cmd) or z.key_fleet_cmd(car))
    p.sent = sent  # type: ignore[attr-defined]
    with p:
        yield p


def _request(port: int, method: str, path: str, headers: dict[str, str], body: bytes | None = None,
             context: ssl.SSLContext | None = None) -> tuple[int, dict]:
    """One request with exactly these headers (Host included: what a browser on a rebinding name sends)."""
    conn = (http.client.HTTPSConnection("127.0.0.1", port, timeout=5, context=context) if context
            else http.client.HTTPConnection("127.0.0.1", port, timeout=5))
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for k, v in headers.items():
            conn.putheader(k, v)
        if body is not None:
            conn.putheader("Content-Length", str(len(body)))
        conn.endheaders(body)
        r = conn.getresponse()
        data = r.read()
        try:
            return r.status, json.loads(data) if data.startswith(b"{") else {}
        except ValueError:
            return r.status, {}
    finally:
        conn.close()


def _ws_status(port: int, host: str, *, origin: str | None = None, protocols: list[str] | None = None) -> int:
    """The HTTP status of a WebSocket handshake on /ws (101 when it opened and sent a state)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    try:
        with ws_connect(f"ws://{host}/ws", sock=sock, origin=origin, subprotocols=protocols,  # type: ignore[arg-type]
                        open_timeout=5) as ws:
            state = json.loads(ws.recv(timeout=5))
            assert "cars" in state and ws.subprotocol == "udssc.v1"
            return 101
    except InvalidStatus as exc:
        return exc.response.status_code


def test_every_api_call_and_the_websocket_need_the_token_on_loopback_too(page: OperatorPage) -> None:
    port, own = page.port, f"127.0.0.1:{page.port}"
    json_ct = {"Host": own, "Content-Type": "application/json"}
    assert _request(port, "POST", "/api/command", json_ct, CMD)[0] == 401
    assert _request(port, "GET", "/api/state", {"Host": own})[0] == 401
    assert _request(port, "GET", "/api/map", {"Host": own})[0] == 401
    assert _ws_status(port, own, protocols=["udssc.v1"]) == 401
    assert _ws_status(port, own, protocols=["udssc.v1", "bearer.not-the-token-0123456789"]) == 401
    assert page.sent == []  # type: ignore[attr-defined]
    assert page.refusals == {"token": 5}

    good = {"Authorization": f"Bearer {page.token}"}
    status, body = _request(port, "POST", "/api/command", {**json_ct, **good}, CMD)
    assert status == 200 and body["cmd"] == "estop"
    assert _request(port, "GET", "/api/state", {"Host": own, **good})[0] == 200
    assert _ws_status(port, own, protocols=["udssc.v1", f"bearer.{page.token}"]) == 101
    assert _request(port, "GET", "/", {"Host": own})[0] == 200  # the page itself holds no data
    assert page.url == f"http://127.0.0.1:{port}/#token={page.token}"


def test_a_dns_rebinding_host_is_refused_even_with_the_token(page: OperatorPage) -> None:
    port = page.port
    good = {"Authorization": f"Bearer {page.token}", "Content-Type": "application/json"}
    for host in (f"evil.example:{port}", f"127.0.0.1:{port + 1}", "127.0.0.1", f"localhost.evil.example:{port}"):
        status, body = _request(port, "POST", "/api/command", {"Host": host, "Origin": f"http://{host}", **good}, CMD)
        assert status == 403 and body["refused"] == "host" and "is not this server" in body["error"], host
    assert _request(port, "GET", "/api/state", {"Host": f"evil.example:{port}", **good})[0] == 403
    assert _request(port, "GET", "/", {"Host": f"evil.example:{port}"})[0] == 403
    assert _ws_status(port, f"evil.example:{port}", origin=f"http://evil.example:{port}",
                      protocols=["udssc.v1", f"bearer.{page.token}"]) == 403
    assert page.sent == []  # type: ignore[attr-defined]
    assert page.refusals == {"host": 7}
    for host in (f"127.0.0.1:{port}", f"localhost:{port}"):  # the names of the address it listens on
        assert _request(port, "POST", "/api/command", {"Host": host, **good}, CMD)[0] == 200


@pytest.mark.parametrize("origin", ["https://{own}", "http://127.0.0.1:{other}", "http://evil.example", "null",
                                    "http://{own}/path", "http://127.0.0.1"])
def test_an_origin_other_than_the_page_own_is_refused(page: OperatorPage, origin: str) -> None:
    port, own = page.port, f"127.0.0.1:{page.port}"
    origin = origin.format(own=own, other=port + 1)
    headers = {"Host": own, "Authorization": f"Bearer {page.token}", "Content-Type": "application/json"}
    status, body = _request(port, "POST", "/api/command", {**headers, "Origin": origin}, CMD)
    assert status == 403 and body["refused"] == "origin", origin
    assert _ws_status(port, own, origin=origin, protocols=["udssc.v1", f"bearer.{page.token}"]) == 403
    assert page.sent == [] and page.refusals == {"origin": 2}  # type: ignore[attr-defined]
    assert _request(port, "POST", "/api/command", {**headers, "Origin": f"http://{own}"}, CMD)[0] == 200


# ---------------------------------------------------------------------------- in Chromium


EVIL_PAGE = """<!doctype html><html><body><script>
window.results = {};
const target = "http://127.0.0.1:%(port)d";
const token = "%(token)s";   // even a leaked token does not help another site
(async () => {
  try {
    const r = await fetch(target + "/api/command", {method: "POST", body: '{"cmd":"estop"}',
      headers: {"Content-Type": "application/json", "Authorization": "Bearer " + token}});
    results.fetch = "status " + r.status;
  } catch (e) { results.fetch = "blocked"; }
  try {
    await fetch(target + "/api/command", {method: "POST", mode: "no-cors", body: '{"cmd":"estop"}',
      headers: {"Content-Type": "text/plain"}});
    results.simple = "sent";
  } catch (e) { results.simple = "blocked"; }
  const ws = new WebSocket("ws://127.0.0.1:%(port)d/ws", ["udssc.v1", "bearer." + token]);
  ws.onmessage = () => { results.ws = "got state"; };
  ws.onclose = () => { results.ws = results.ws || "refused"; };
})();
</script></body></html>"""


@pytest.fixture(scope="module")
def rebinding_browser() -> Iterator[Any]:
    """Headless Chromium where evil.example resolves to this machine (what DNS rebinding achieves)."""
    driver = chromium(1400, 900, "--host-resolver-rules=MAP evil.example 127.0.0.1")
    yield driver
    driver.quit()


@pytest.fixture
def evil_site() -> Iterator[tuple[int, list[str]]]:
    """Another web site on this machine: (port, the pages it serves, set by the test)."""
    body: list[str] = [""]

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            data = body[0].encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: Any) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address[1], body
    server.shutdown()
    server.server_close()


@pytest.mark.timeout(120)
def test_in_chromium_a_rebinding_name_and_another_site_cannot_use_the_page(
        router: tuple[Any, str], rebinding_browser: Any, evil_site: tuple[int, list[str]]) -> None:
    sent: list = []
    with OperatorPage(router[0], CITY, port=free_port(),
                      send=lambda session, cmd, car: sent.append(cmd) or z.key_fleet_cmd(car)) as page:
        # DNS rebinding: evil.example now points at this machine; even the static page is refused
        rebinding_browser.get(f"http://evil.example:{page.port}/#token={page.token}")
        text = rebinding_browser.find_element(By.TAG_NAME, "body").text
        assert "is not this server" in text and not rebinding_browser.find_elements(By.ID, "btn-estop")
        assert page.refusals.get("host", 0) >= 1

        # another site open in the same browser, even knowing the token
        port, body = evil_site
        body[0] = EVIL_PAGE % {"port": page.port, "token": page.token}
        rebinding_browser.get(f"http://evil.example:{port}/")
        results = wait_until(lambda: (r := rebinding_browser.execute_script("return window.results")) and
                             {"fetch", "simple", "ws"} <= set(r) and r, timeout=15)
        assert results == {"fetch": "blocked", "simple": "sent", "ws": "refused"}, results
        assert sent == [], "another site's request became a fleet command"
        assert page.refusals.get("origin", 0) >= 3  # the preflight, the simple POST, the WebSocket


@pytest.mark.timeout(120)
def test_the_page_shows_the_refusals_to_the_operator(router: tuple[Any, str], browser: Any) -> None:
    with OperatorPage(router[0], CITY, port=free_port()) as page:
        browser.get(page.url)
        assert wait_until(lambda: browser.find_element(By.ID, "conn").get_attribute("data-state") == "up")
        assert browser.find_element(By.ID, "refused").text == ""
        for _ in range(2):
            _request(page.port, "GET", "/api/state", {"Host": f"evil.example:{page.port}"})
        _request(page.port, "GET", "/api/state", {"Host": f"127.0.0.1:{page.port}"})
        assert wait_until(lambda: browser.find_element(By.ID, "refused").text == "requests refused: host 2, token 1")


# ---------------------------------------------------------------------------- TLS off loopback


@pytest.fixture(scope="module")
def fleet_pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("pki") / "pki"
    pki.init_ca(d)
    pki.issue(d, ["mainframe"], sans=["IP:192.0.2.10"])
    return d


def test_off_loopback_the_page_refuses_plain_http_and_serves_https_with_the_fleet_certificate(
        client: Any, fleet_pki: Path) -> None:
    with pytest.raises(PageError, match="without TLS"):
        OperatorPage(client, CITY, host="0.0.0.0", port=free_port())
    cert, key = fleet_pki / "mainframe.pem", fleet_pki / "mainframe.key"
    with OperatorPage(client, CITY, host="0.0.0.0", port=free_port(), tls_cert=cert, tls_key=key) as page:
        assert page.url == f"https://192.0.2.10:{page.port}/#token={page.token}"  # a name of its certificate
        ctx = ssl.create_default_context(cafile=str(fleet_pki / "ca.pem"))
        good = {"Host": f"127.0.0.1:{page.port}", "Authorization": f"Bearer {page.token}"}
        assert _request(page.port, "GET", "/api/state", good, context=ctx)[0] == 200
        assert _request(page.port, "GET", "/api/state", {**good, "Host": f"192.0.2.10:{page.port}"},
                        context=ctx)[0] == 200
        assert _request(page.port, "GET", "/api/state", {**good, "Host": f"evil.example:{page.port}"},
                        context=ctx)[0] == 403
        assert _request(page.port, "GET", "/api/state", {**good, "Origin": f"http://127.0.0.1:{page.port}"},
                        context=ctx)[0] == 403  # the page is https: an http origin is another site
        with pytest.raises((http.client.HTTPException, ConnectionError, OSError)):
            _request(page.port, "GET", "/api/state", good)  # plain HTTP: no answer in clear

"""A loopback TCP proxy between one car and the router, to stall or cut that car's Zenoh link.

``stall()`` stops forwarding in both directions (the bytes wait in the sockets' buffers, as on a
Wi-Fi link that stops moving data); ``resume()`` lets them through. ``cut()`` closes every
connection and refuses new ones until ``restore()`` (the car's session sees the router gone and
reconnects by itself). TLS passes through untouched: the proxy only moves bytes.
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading


class LinkProxy:
    def __init__(self, target_host: str, target_port: int) -> None:
        self._target = (target_host, target_port)
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._lock = threading.Lock()
        self._pairs: list[tuple[socket.socket, socket.socket]] = []
        self._flowing = threading.Event()
        self._flowing.set()
        self._cut = False
        self._stop = threading.Event()
        self.connections = 0
        self.refused = 0
        threading.Thread(target=self._accept, name="link-proxy", daemon=True).start()

    def _accept(self) -> None:
        self._listener.settimeout(0.1)
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            if self._cut:
                self.refused += 1
                client.close()
                continue
            try:
                upstream = socket.create_connection(self._target, timeout=2.0)
            except OSError:
                client.close()
                continue
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._pairs.append((client, upstream))
            self.connections += 1
            threading.Thread(target=self._pump, args=(client, upstream), daemon=True).start()

    def _pump(self, a: socket.socket, b: socket.socket) -> None:
        other = {a: b, b: a}
        try:
            while not self._stop.is_set():
                if not self._flowing.wait(0.1):
                    continue  # stalled: leave the bytes where they are
                ready, _, _ = select.select([a, b], [], [], 0.1)
                for s in ready:
                    data = s.recv(65536)
                    if not data:
                        return
                    other[s].sendall(data)
        except OSError:
            return
        finally:
            self._close_pair(a, b)

    def _close_pair(self, a: socket.socket, b: socket.socket) -> None:
        with self._lock:
            if (a, b) in self._pairs:
                self._pairs.remove((a, b))
        for s in (a, b):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def stall(self) -> None:
        self._flowing.clear()

    def resume(self) -> None:
        self._flowing.set()

    def cut(self) -> None:
        """Close every connection now and refuse new ones until :meth:`restore`."""
        self._cut = True
        with self._lock:
            pairs = list(self._pairs)
        for a, b in pairs:
            self._close_pair(a, b)

    def restore(self) -> None:
        self._cut = False

    def fail(self, *, cut: bool) -> None:
        """The link goes bad: cut (connections closed, new ones refused) or stalled (no byte moves)."""
        if cut:
            self.cut()
        else:
            self.stall()

    def heal(self) -> None:
        """The link is good again, whichever way it failed."""
        self.restore()
        self.resume()

    def close(self) -> None:
        self._stop.set()
        self._flowing.set()
        self.cut()
        self._listener.close()

"""systemd ``sd_notify`` over the NOTIFY_SOCKET datagram socket (Type=notify, WatchdogSec).

No dependency: the protocol is one AF_UNIX datagram of ``KEY=VALUE`` lines; an address starting
with ``@`` is in the abstract namespace. Without NOTIFY_SOCKET every call is a no-op.
"""

from __future__ import annotations

import os
import socket


def notify(state: str, env: dict[str, str] | None = None) -> bool:
    """Send ``state`` (e.g. "READY=1", "WATCHDOG=1", "STATUS=...") to systemd; False if not under systemd."""
    addr = (env if env is not None else os.environ).get("NOTIFY_SOCKET", "")
    if not addr:
        return False
    if addr[0] == "@":
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(state.encode())
    except OSError:
        return False
    return True


def watchdog_period_s(env: dict[str, str] | None = None) -> float | None:
    """Half of WATCHDOG_USEC (systemd's advice for the ping period), or None without a watchdog."""
    e = env if env is not None else os.environ
    usec = e.get("WATCHDOG_USEC")
    pid = e.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return int(usec) / 2e6
    except ValueError:
        return None

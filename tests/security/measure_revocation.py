"""How long a revoked car stays connected to a running, secured router that re-opens on a revocation.

    .venv/bin/python tests/security/measure_revocation.py [--runs N]

Each run: a fresh fleet PKI, a router re-opened by its owner on a revocation (``sec_helpers.ReopeningRouter``,
what ``open_router(on_revoked=...)`` is for), car m1 connected as a Pi is (retrying forever) and putting its
InfoSet at 100 Hz, an operator subscribed to every InfoSet. Times are from the moment ``udssc pki revoke m1``
returned: the car's link was closed, the last m1 sample reached the operator, the router logged the
car's refused reconnect, and car s1 (not revoked, dropped by the re-open too) was connected again.
A measurement, not a test (nothing is asserted).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import zenoh
from sec_helpers import LogLines, ReopeningRouter, free_port

from mainframe.config import RouterConfig
from mainframe.pki import files_for, init_ca, issue
from mainframe.pki import main as pki_main
from mainframe.router import client_config, security_from_pki
from protocol import zenoh_v1 as z


def _wait(cond: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def one_run(base: Path, work: Path) -> dict[str, float]:
    d = work / "pki"
    shutil.copytree(base, d)
    port = free_port()
    rc = RouterConfig(listen=(f"tls/localhost:{port}",), lease_ms=2000)
    router = ReopeningRouter(rc, security_from_pki(d, cars=("m1", "s1")))
    ep = [f"tls/localhost:{port}"]
    car = zenoh.open(client_config(ep, connect_timeout_ms=None, tls=files_for(d, "m1")))
    other = zenoh.open(client_config(ep, connect_timeout_ms=None, tls=files_for(d, "s1")))
    other_back = [0.0]
    other.info.declare_link_events_listener(
        lambda e: e.kind == zenoh.SampleKind.PUT and other_back.__setitem__(0, time.monotonic()))
    op = zenoh.open(client_config(ep, connect_timeout_ms=None, tls=files_for(d, "operator")))
    last_m1 = [0.0]
    first = threading.Event()

    def on_info(sample: Any) -> None:
        if str(sample.key_expr) == z.key_info("m1"):
            last_m1[0] = time.monotonic()
            first.set()

    sub = op.declare_subscriber(z.KEY_ALL_INFO, on_info)
    closed_at = [0.0]
    car.info.declare_link_events_listener(
        lambda e: e.kind == zenoh.SampleKind.DELETE and not closed_at[0] and closed_at.__setitem__(0, time.monotonic()))
    pub = car.declare_publisher(z.key_info("m1"))
    stop = threading.Event()

    def put_loop() -> None:
        while not stop.wait(0.01):
            pub.put(b"{}")

    putter = threading.Thread(target=put_loop, daemon=True)
    putter.start()
    try:
        if not first.wait(10):
            raise RuntimeError("m1's InfoSets never reached the operator before the revocation")
        with LogLines("mainframe.router") as logs:
            with contextlib.redirect_stdout(io.StringIO()):
                code = pki_main(["revoke", "m1", "--dir", str(d), "--reason", "measured"])
            t0 = time.monotonic()
            if code != 0:
                raise RuntimeError("udssc pki revoke failed")
            if not router.reopened.wait(10):
                raise RuntimeError("the router never re-opened")
            if logs.wait_for("refused m1", timeout=15) is None:
                raise RuntimeError("the router never logged m1's refused reconnect")
            t_refused = time.monotonic()
            if not _wait(lambda: other_back[0] > t0, 15):
                raise RuntimeError("s1 never reconnected")
        return {"link closed": closed_at[0] - t0, "last m1 sample": last_m1[0] - t0,
                "refused reconnect": t_refused - t0, "s1 (not revoked) back": other_back[0] - t0}
    finally:
        stop.set()
        putter.join()
        sub.undeclare()
        car.close()
        other.close()
        op.close()
        router.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        init_ca(base)
        issue(base, ["mainframe", "operator", "m1", "s1"])
        rows = []
        for i in range(args.runs):
            work = Path(tmp) / f"run{i}"
            work.mkdir()
            rows.append(one_run(base, work))
            print(f"run {i + 1}: " + ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in rows[-1].items()), flush=True)
    for k in rows[0]:
        vals = [r[k] * 1000 for r in rows]
        print(f"{k}: median {statistics.median(vals):.0f} ms, min {min(vals):.0f} ms, max {max(vals):.0f} ms "
              f"({len(vals)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

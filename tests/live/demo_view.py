"""A `make demo`-like run seen through the live view and the operator page (not a test: run it).

    .venv/bin/python tests/live/demo_view.py --out out/demo-view

Starts ``udssc sim merge --realtime`` (10 cars, optimal) on a known endpoint, opens a client of
its router with a LiveView and an OperatorPage, opens the page in headless Chromium, saves a
screenshot once four cars are queued, prints one decoded /city/cars entity as a Foxglove client
receives it, clicks E-STOP and waits until every car reports ``stopped``, then ends the run.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent / "mainframe"))
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"  # Debian's chromium, chromium-driver


def main() -> int:
    import websockets
    from live_helpers import CITY, wait_until
    from mf_helpers import free_port, open_client
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from test_live_foxglove import SUBPROTOCOLS, FoxgloveClient

    from mainframe.live import LiveView
    from mainframe.scene import TOPIC_CARS, TOPIC_MAP, TOPIC_TF, TOPIC_ZONES
    from mainframe.web import OperatorPage

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/demo-view"))
    out = ap.parse_args().out
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = subprocess.Popen([sys.executable, "-m", "udssc.cli", "sim", "merge", "--zenoh-listen", endpoint, "--realtime",
                            "--controller", "optimal", "--out", str(out / "run"), "--no-progress"],
                           stdout=(out / "sim.log").open("w"), stderr=subprocess.STDOUT, start_new_session=True)
    driver = None
    try:
        session = wait_until(lambda: _try_client(open_client, endpoint), timeout=60, interval=0.5)
        view = LiveView(session, CITY, port=free_port()).start()
        page = OperatorPage(session, CITY, port=free_port()).start()
        print(f"live view {view.url}, page {page.url}", flush=True)
        opts = webdriver.ChromeOptions()
        opts.binary_location = CHROMIUM
        for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                  "--window-size=1600,1000"):
            opts.add_argument(a)
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
        driver.get(page.url)

        def state() -> dict:
            return driver.execute_script("return window.udssc.state()") or {"cars": []}

        wait_until(lambda: sum(1 for c in state()["cars"] if c["queue_i"]) >= 4, timeout=120, interval=0.2)
        driver.save_screenshot(str(out / "page-during-run.png"))
        print("screenshot", out / "page-during-run.png")
        print("cars:", {c["id"]: (c["mode"], c["queue_i"], round(c["t_m_s"], 2)) for c in state()["cars"]})

        async def one_scene() -> tuple[dict, object]:
            async with websockets.connect(view.url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
                fg = FoxgloveClient(ws)
                await fg.handshake({TOPIC_MAP, TOPIC_CARS, TOPIC_ZONES, TOPIC_TF})
                await fg.subscribe({TOPIC_CARS})
                return await fg.next_message(TOPIC_CARS, lambda m: any(
                    e.id.startswith("car/") and "t_m -" not in e.texts[0].text for e in m.entities))

        ch, scene = asyncio.run(asyncio.wait_for(one_scene(), 60))
        car = next(e for e in scene.entities if e.id.startswith("car/") and "t_m -" not in e.texts[0].text)
        print("channel", {k: ch[k] for k in ("topic", "encoding", "schemaName", "schemaEncoding")})
        print("a decoded /city/cars entity:\n", car)
        driver.find_element("id", "btn-estop").click()
        t0 = time.monotonic()
        stopped = wait_until(lambda: state()["cars"] and all(c["state"] == "stopped" for c in state()["cars"]), 30)
        print(f"every car stopped after E-STOP: {bool(stopped)} ({time.monotonic() - t0:.2f} s wall, as seen by "
              f"the page)", {c["id"]: c["stop_reason"] for c in state()["cars"]})
        driver.save_screenshot(str(out / "page-after-estop.png"))
        print("decoding: view", view.stats.ok, dict(view.stats.rejected), "page", page.stats.ok,
              dict(page.stats.rejected))
        page.stop()
        view.stop()
        session.close()
    finally:
        if driver is not None:
            driver.quit()
        os.killpg(sim.pid, signal.SIGTERM)
        sim.wait(30)
    return 0


def _try_client(open_client: object, endpoint: str) -> object:
    try:
        return open_client(endpoint)  # type: ignore[operator]
    except Exception:
        return None


if __name__ == "__main__":
    raise SystemExit(main())

"""What the live view and the operator page cost the mainframe (not a test: run it).

    .venv/bin/python tests/live/bench_live.py --cars 10 35 --seconds 15

Process A is the router, as ``udssc mainframe`` opens it, with or without a LiveView and an
OperatorPage on its own session; process B is a synthetic fleet on a client session at the
contract's rates (Pose 100 Hz, InfoSet 50 Hz, CarTelemetry 10 Hz per car, the queue at 10 Hz,
FleetStatus at 1 Hz), plus a Foxglove client subscribed to every channel and a page client on
the WebSocket. The figure is A's CPU (user + system) over the window, off and on.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent / "mainframe"))


def _router(endpoint: str, on: str, fox_port: int, web_port: int, seconds: float, ready: mp.Event,
            out: mp.Queue) -> None:
    from live_helpers import CITY

    from mainframe.config import RouterConfig
    from mainframe.live import LiveView
    from mainframe.router import open_router
    from mainframe.web import OperatorPage

    session = open_router(RouterConfig(listen=(endpoint,)))
    parts = []
    if on in ("both", "foxglove"):
        parts.append(LiveView(session, CITY, port=fox_port).start())
    if on in ("both", "web"):
        parts.append(OperatorPage(session, CITY, port=web_port).start())
    ready.set()
    time.sleep(3.0)  # warm-up: the fleet connects, the clients subscribe
    t0, c0 = time.monotonic(), os.times()
    time.sleep(seconds)
    t1, c1 = time.monotonic(), os.times()
    cpu = (c1.user - c0.user + c1.system - c0.system) / (t1 - t0)
    extra = {}
    if isinstance(parts[0] if parts else None, LiveView):
        extra = {"fox_sent": parts[0].sent, "fox_ticks": parts[0].ticks, "decoded": parts[0].stats.ok,
                 "rejected": parts[0].stats.rejected_total}
    for p in parts:
        p.stop()
    session.close()
    out.put({"cpu": cpu, **extra})


def _fleet(endpoint: str, cars: int, on: str, fox_port: int, web_port: int, stop: mp.Event) -> None:
    import websockets
    from live_helpers import CITY, ZONE, info_for, station_pose, telemetry_for
    from mf_helpers import open_client

    from protocol import zenoh_v1 as z

    session = open_client(endpoint)
    ids = [f"m{k + 1}" if k % 2 == 0 else f"s{k + 1}" for k in range(cars)]
    roads = {cid: "main" if cid[0] == "m" else "secondary" for cid in ids}
    pubs = {}

    def put(key: str, msg: object) -> None:
        p = pubs.get(key) or pubs.setdefault(key, session.declare_publisher(key))
        p.put(z.encode(msg))

    received = {"fox": 0, "web": 0}

    async def clients() -> None:
        async def fox() -> None:
            async with websockets.connect(f"ws://127.0.0.1:{fox_port}", subprotocols=["foxglove.sdk.v1"],
                                          max_size=None) as ws:
                subscribed: set[int] = set()
                while not stop.is_set():
                    msg = await ws.recv()
                    if isinstance(msg, str):
                        m = json.loads(msg)
                        if m["op"] == "advertise":
                            subs = [{"id": c["id"], "channelId": c["id"]} for c in m["channels"]
                                    if c["id"] not in subscribed]
                            subscribed.update(s["id"] for s in subs)
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    else:
                        received["fox"] += 1

        async def web() -> None:
            async with websockets.connect(f"ws://127.0.0.1:{web_port}/ws", max_size=None) as ws:
                while not stop.is_set():
                    json.loads(await ws.recv())
                    received["web"] += 1

        await asyncio.gather(*([fox()] if on in ("both", "foxglove") else []),
                             *([web()] if on in ("both", "web") else []))

    if on:
        threading.Thread(target=lambda: asyncio.run(clients()), daemon=True).start()
    spacing = {r: CITY.road(r).length_m / max(1, sum(1 for c in ids if roads[c] == r)) for r in CITY.roads}
    k, t0 = 0, time.time()
    while not stop.is_set():
        t = time.time() - t0 + 1.0
        for n, cid in enumerate(ids):
            road = roads[cid]
            p = (0.2 * t + n // 2 * spacing[road]) % CITY.road(road).length_m - 1.0
            put(z.key_pose(cid), station_pose(cid, road, p, t))
            if k % 2 == 0:
                put(z.key_info(cid), info_for(cid, road, p, t, t_m_s=t + 3))
            if k % 10 == 0:
                put(z.key_telemetry(cid), telemetry_for(cid, t))
        if k % 10 == 0:
            put(z.key_queue(ZONE.id), z.QueueSnapshot(ZONE.id, t, k // 10, tuple(
                z.QueueEntry(cid, i + 1, 1, roads[cid], 1.0) for i, cid in enumerate(ids[:6]))))
        if k % 100 == 0:
            put(z.KEY_FLEET_STATUS, z.FleetStatus(t, tuple(z.FleetCar(c, True, "1", "1", 5000, "running", t)
                                                            for c in ids)))
        k += 1
        time.sleep(max(0.0, t0 + k * 0.01 - time.time()))
    session.close()


def run(cars: int, on: str, seconds: float) -> dict:
    from mf_helpers import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fox_port, web_port = free_port(), free_port()
    ctx = mp.get_context("spawn")
    ready, stop, out = ctx.Event(), ctx.Event(), ctx.Queue()
    a = ctx.Process(target=_router, args=(endpoint, on, fox_port, web_port, seconds, ready, out))
    a.start()
    ready.wait(30)
    b = ctx.Process(target=_fleet, args=(endpoint, cars, on, fox_port, web_port, stop))
    b.start()
    res = out.get(timeout=seconds + 60)
    stop.set()
    a.join(10)
    b.join(10)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cars", type=int, nargs="+", default=[10, 35])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--parts", nargs="+", default=["both"], choices=["both", "foxglove", "web"])
    args = ap.parse_args()
    for n in args.cars:
        off = run(n, "", args.seconds)
        for parts in args.parts:
            on = run(n, parts, args.seconds)
            print(f"{n:3d} cars: router alone {100 * off['cpu']:5.1f} % of a core, with {parts:8s} "
                  f"{100 * on['cpu']:5.1f} % (+{100 * (on['cpu'] - off['cpu']):.1f} %); "
                  f"{json.dumps({k: v for k, v in on.items() if k != 'cpu'})}", flush=True)


if __name__ == "__main__":
    main()

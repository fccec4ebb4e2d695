"""Zenoh: pose-publish -> car-receives latency through a real router on loopback, against the
floor of the same machine's raw TCP loopback round trip, measured in the same run."""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path

from bench.core import Result, bench, percentile
from protocol import zenoh_v1 as z

CMD = "python -m bench.run zenoh"
N_SAMPLES = 3000
RATE_HZ = 500.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tcp_round_trips(n: int) -> list[float]:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]

    def echo() -> None:
        conn, _ = server.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with conn:
            while data := conn.recv(256):
                conn.sendall(data)

    thread = threading.Thread(target=echo, daemon=True)
    thread.start()
    client = socket.create_connection(("127.0.0.1", port))
    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    payload = b"x" * 128  # about the size of a Pose payload
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        client.sendall(payload)
        got = 0
        while got < len(payload):
            got += len(client.recv(256))
        out.append(time.perf_counter() - t0)
    client.close()
    server.close()
    thread.join(timeout=2)
    return out


def _zenoh_one_way(n: int, pki: Path | None = None) -> tuple[list[float], float]:
    """One-way pose latencies through a router, and the router's CPU share meanwhile. With ``pki``:
    mTLS on every link and the access control of ``mainframe/acl.py`` (what ``--secure`` runs)."""
    import zenoh

    from mainframe.acl import acl_config, apply_acl
    from mainframe.pki import files_for

    if pki is None:
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        router_conf = z.make_config("router", listen=[endpoint])
        car_tls = mf_tls = None
    else:
        endpoint = f"tls/localhost:{_free_port()}"
        router_conf = apply_acl(z.make_config("router", listen=[endpoint], tls=files_for(pki, "mainframe")),
                                acl_config(["bench"]))
        car_tls, mf_tls = files_for(pki, "bench"), files_for(pki, "mainframe")
    latencies: list[float] = []
    done = threading.Event()
    with zenoh.open(router_conf), \
            zenoh.open(z.make_config("client", connect=[endpoint], tls=car_tls)) as car, \
            zenoh.open(z.make_config("client", connect=[endpoint], tls=mf_tls)) as mainframe:

        def on_pose(sample) -> None:
            now = time.perf_counter()
            pose = z.decode(z.Pose, sample.payload.to_bytes())
            latencies.append(now - pose.t_publish_s)
            if len(latencies) >= n:
                done.set()

        sub = car.declare_subscriber(z.key_pose("bench"), on_pose)
        pub = mainframe.declare_publisher(z.key_pose("bench"))
        # wait until the route exists: publish until the first sample arrives
        deadline = time.monotonic() + 10
        while not latencies and time.monotonic() < deadline:
            pub.put(z.encode(z.Pose("bench", 1.0, 0.0, 0.0, 0.0, t_publish_s=time.perf_counter())))
            time.sleep(0.01)
        latencies.clear()
        period = 1.0 / RATE_HZ
        next_t = time.perf_counter()
        cpu0, t0 = time.process_time(), time.perf_counter()
        for i in range(n):
            next_t += period
            while time.perf_counter() < next_t:
                time.sleep(period / 4)
            pub.put(z.encode(z.Pose("bench", float(i), 0.1, 0.2, 0.3, t_publish_s=time.perf_counter())))
        done.wait(10)
        cpu_share = (time.process_time() - cpu0) / (time.perf_counter() - t0)  # router + both clients: this process
        sub.undeclare()
        pub.undeclare()
    return latencies, cpu_share


@bench("zenoh")
def zenoh_latency() -> list[Result]:
    from mainframe.pki import init_ca, issue

    tcp = _tcp_round_trips(N_SAMPLES)
    one_way, cpu = _zenoh_one_way(N_SAMPLES)
    with tempfile.TemporaryDirectory() as d:
        init_ca(d)
        issue(d, ["mainframe", "bench"])
        secure, cpu_secure = _zenoh_one_way(N_SAMPLES, Path(d))
    tcp50, tcp99 = percentile(tcp, 50) * 1e6, percentile(tcp, 99) * 1e6
    z50, z99 = percentile(one_way, 50) * 1e6, percentile(one_way, 99) * 1e6
    s50, s99 = percentile(secure, 50) * 1e6, percentile(secure, 99) * 1e6
    note = f"{len(one_way)} poses at {RATE_HZ:.0f} Hz via router; limit = raw TCP loopback round trip"
    sec = "the same over mTLS with the access control (--secure); limit = plain TCP through the router"
    return [
        Result("zenoh.pose_latency_p50", z50, "us", tcp50, CMD, note),
        Result("zenoh.pose_latency_p99", z99, "us", tcp99, CMD, note),
        Result("zenoh.pose_latency_p99_vs_tick", z99, "us", 20_000.0, CMD, "limit = the 20 ms control tick"),
        Result("zenoh.secure_pose_latency_p50", s50, "us", z50, CMD, sec),
        Result("zenoh.secure_pose_latency_p99", s99, "us", z99, CMD, sec),
        Result("zenoh.secure_cpu_share", cpu_secure, "cores", cpu, CMD,
               f"router + 2 clients at {RATE_HZ:.0f} Hz over mTLS+ACL; limit = the same over plain TCP"),
        Result("tcp.loopback_rtt_p50", tcp50, "us", tcp50, CMD, "the reference itself"),
    ]

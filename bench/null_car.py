"""A car's I/O and nothing else, at the contract's rates: what a ``udssc car`` process costs on this
machine before its own work (bench ``runtime_floor``).

``python -m bench.null_car --connect EP --port PTY --duration S`` is the car side: Zenoh's runtime as
``udssc car`` runs it (:data:`pi_runtime.service.CAR_ZENOH_RUNTIME`), one client session subscribed
as :class:`pi_runtime.service.ZenohIO` is on the wall clock (ring channels: its pose, its zone's
queue, the digest, the fleet commands, five cars' information sets), and a 50 Hz loop that sleeps
to the next tick, takes every sample's bytes (no decoding), reads the serial port without waiting,
writes one wheel command frame, and publishes one information set (telemetry at 10 Hz). It prints
its CPU by thread kind and its wake-ups as JSON. :func:`run_floor` is the other side: a router
that publishes what 34 other cars and the mainframe send one car, and the firmware's two frames a
tick on the pty.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import time
import tty
from pathlib import Path

from protocol import zenoh_v1 as z
from protocol.serial import encode_frame
from protocol.serial_messages import Ack, SetWheelSpeeds, Telemetry

RATE_HZ = 50
CAR = "m1"
INTEREST = ("m2", "m3", "m4", "s1", "s2")  # about what a car among 35 follows or yields to (ZenohIO)
ZONE = "z1"
INFO_BYTES = 330  # an information set's JSON, about
DIGEST_BYTES = 10_800  # the digest of 34 information sets, about


def _car(endpoint: str, port: str, duration_s: float, warmup_s: float) -> dict:
    import zenoh

    from sim_harness.car_in_loop import by_kind, threads_now

    keys = [z.key_pose(CAR), z.key_queue(ZONE), z.KEY_INFO_DIGEST, z.key_fleet_cmd(CAR), z.key_fleet_cmd(None),
            *(z.key_info(c) for c in INTEREST)]
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd)
    command = encode_frame(SetWheelSpeeds(120, 125), 1)
    info, telemetry = b"i" * INFO_BYTES, b"t" * 900
    with zenoh.open(z.make_config("client", connect=[endpoint])) as session:
        subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(64)) for k in keys]
        pub_info = session.declare_publisher(z.key_info(CAR))
        pub_tel = session.declare_publisher(z.key_telemetry(CAR))
        period = 1.0 / RATE_HZ
        start = next_t = time.monotonic()
        before: dict | None = None
        t0 = 0.0
        samples = frames_bytes = ticks = 0
        while True:
            now = time.monotonic()
            if before is None and now - start >= warmup_s:
                before, t0, samples, frames_bytes, ticks = threads_now(os.getpid()), now, 0, 0, 0
            if before is not None and now - t0 >= duration_s:
                break
            for s in subs:
                while (sample := s.try_recv()) is not None:
                    sample.payload.to_bytes()
                    samples += 1
            if select.select([fd], [], [], 0)[0]:
                frames_bytes += len(os.read(fd, 256))
            os.write(fd, command)
            pub_info.put(info)
            if ticks % (RATE_HZ // 10) == 0:
                pub_tel.put(telemetry)
            ticks += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()
        wall_s = time.monotonic() - t0
        assert before is not None
        cpu, wakeups = by_kind(threads_now(os.getpid()), before)
    os.close(fd)
    return {"wall_s": round(wall_s, 3), "ticks": ticks, "samples_per_s": round(samples / wall_s, 1),
            "serial_bytes_per_s": round(frames_bytes / wall_s, 1),
            "cpu_per_wall_s": round(sum(cpu.values()) / wall_s, 4),
            "cpu_per_wall_s_by_thread": {k: round(v / wall_s, 4) for k, v in cpu.items()},
            "wakeups_per_s_by_thread": {k: round(v / wall_s, 1) for k, v in wakeups.items()}}


def run_floor(duration_s: float = 20.0, warmup_s: float = 3.0) -> dict:
    """The null car in a child process against this process's router and firmware frames; its report."""
    import zenoh

    from pi_runtime.service import CAR_ZENOH_RUNTIME
    from sim_harness.merge import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    port = os.ttyname(slave)
    tel = encode_frame(Telemetry(*range(20)), 7)
    ack = encode_frame(Ack(1, SetWheelSpeeds.ID), 8)
    pose, queue = b"p" * 200, b"q" * 400
    info, digest = b"i" * INFO_BYTES, b"d" * DIGEST_BYTES
    with zenoh.open(z.make_config("router", listen=[endpoint])) as router:
        pubs = {k: router.declare_publisher(k) for k in
                [z.key_pose(CAR), z.key_queue(ZONE), z.KEY_INFO_DIGEST, *(z.key_info(c) for c in INTEREST)]}
        env = dict(os.environ, ZENOH_RUNTIME=CAR_ZENOH_RUNTIME)
        proc = subprocess.Popen([sys.executable, "-m", "bench.null_car", "--connect", endpoint, "--port", port,
                                 "--duration", str(duration_s), "--warmup", str(warmup_s)],
                                stdout=subprocess.PIPE, env=env, cwd=Path(__file__).resolve().parents[1])
        period = 1.0 / RATE_HZ
        next_t = time.monotonic()
        k = 0
        try:
            while proc.poll() is None:
                # one tick of what reaches a car among 35: two poses (100 Hz motion capture), the queue,
                # five cars' information sets, the digest at 2 Hz; the firmware's telemetry and ack
                pubs[z.key_pose(CAR)].put(pose)
                pubs[z.key_queue(ZONE)].put(queue)
                for c in INTEREST:
                    pubs[z.key_info(c)].put(info)
                if k % (RATE_HZ // 2) == 0:
                    pubs[z.KEY_INFO_DIGEST].put(digest)
                time.sleep(period / 2)
                pubs[z.key_pose(CAR)].put(pose)
                os.write(master, tel + ack)
                try:
                    while os.read(master, 4096):
                        pass
                except BlockingIOError:
                    pass
                k += 1
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
            out, _ = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            os.close(master)
            os.close(slave)
    if proc.returncode != 0:
        raise RuntimeError(f"the null car exited with {proc.returncode}")
    return json.loads(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.null_car", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", required=True)
    p.add_argument("--port", required=True)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--warmup", type=float, default=3.0)
    args = p.parse_args(argv)
    print(json.dumps(_car(args.connect, args.port, args.duration, args.warmup)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``udssc car --config car.toml [--id ID] [--port PORT] [--connect ENDPOINT ...]``.

Argument parsing stays here; :func:`run` takes a validated config so tests can call it.
SIGTERM/SIGINT stop the loop; the motors are stopped (Stop acked or timed out) before exit.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from pi_runtime.config import CarConfig, ConfigError, load_config
from pi_runtime.link import FirmwareLink, LinkParams, PySerialTransport
from pi_runtime.sdnotify import notify
from pi_runtime.service import Service, ZenohIO
from protocol import zenoh_v1 as z

log = logging.getLogger("udssc.car")


def make_link(cfg: CarConfig) -> FirmwareLink:
    s = cfg.serial
    params = LinkParams(kp_milli=s.kp_milli, watchdog_ms=s.watchdog_ms, telemetry_hz=s.telemetry_hz,
                        ack_timeout_s=s.ack_timeout_s,
                        # lockstep: one request only (the firmware cannot answer before every car has
                        # joined, and a resend on a wall-clock timeout would make the byte stream vary)
                        hello_timeout_s=cfg.service.sim_timeout_s * 12 if cfg.service.clock == "sim"
                        else s.hello_timeout_s,
                        hello_attempts=0 if cfg.service.clock == "sim" else 4,
                        reconnect_period_s=s.reconnect_period_s)
    return FirmwareLink(lambda: PySerialTransport(s.port, s.baud), params)


def run(cfg: CarConfig, stop: threading.Event | None = None) -> int:
    """Run one car until ``stop`` is set (or SIGTERM); returns the exit code."""
    import zenoh

    stop = stop or threading.Event()
    link = make_link(cfg)
    conf = z.make_config("client", connect=list(cfg.zenoh.connect), lease_ms=cfg.zenoh.lease_ms,
                         keep_alive=cfg.zenoh.keep_alive)
    link.start()
    code = 0
    try:
        with zenoh.open(conf) as session:
            io = ZenohIO(cfg, session)
            svc = Service(cfg, link, publish=io.publish)
            io.attach(svc)
            log.info("car %s on %s (%s clock, %s controller)", cfg.id, cfg.serial.port, cfg.service.clock,
                     cfg.service.controller)
            try:
                if cfg.service.clock == "sim":
                    svc.run_sim(stop, io.publish_ready)
                else:
                    svc.run_wall(stop)
            finally:
                notify("STOPPING=1")
                svc.shutdown()
                est = svc.last_estimate
                if est is not None:  # the final state (stopped: shutdown) for the fleet view
                    svc.publish_telemetry(svc.clock() if cfg.service.clock == "wall" else est.t_s)
                io.close()
            if svc.state == "fault":
                code = 1
    finally:
        link.close()
    return code


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="udssc car", description="the on-board program of one udssc car")
    ap.add_argument("--config", required=True, help="car TOML file (see pi_runtime/deploy/car.example.toml)")
    ap.add_argument("--id", help="override the car id")
    ap.add_argument("--port", help="override serial.port")
    ap.add_argument("--connect", action="append", help="override zenoh.connect (repeatable), e.g. tcp/10.0.0.1:7447")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config, car_id=args.id, port=args.port, connect=args.connect)
    except ConfigError as exc:
        print(f"udssc car: invalid configuration: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return run(cfg, stop)


if __name__ == "__main__":
    sys.exit(main())

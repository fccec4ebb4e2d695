"""``udssc car --config car.toml [--id ID] [--port PORT] [--connect ENDPOINT ...]``.

Argument parsing stays here; :func:`run` takes a validated config so tests can call it.
SIGTERM/SIGINT stop the loop; the motors are stopped (Stop acked or timed out) before exit.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pi_runtime.calibrate import CalibratedService
from pi_runtime.config import CarConfig, ConfigError, load_config
from pi_runtime.link import FirmwareLink, LinkParams, PortOpener, wheels_message
from pi_runtime.sdnotify import notify
from pi_runtime.service import CAR_ZENOH_RUNTIME, ZenohIO, build_id_of
from protocol import zenoh_v1 as z
from protocol.citymap import load_map
from udssc.stopping import CAR_STOP_GRACE_S, StopSignals

log = logging.getLogger("udssc.car")

# what the firmware counted of the frames it received (its telemetry), reported as fw_<name>
FW_LINK_ERRORS = ("err_crc", "err_framing", "err_length", "err_version", "err_unknown_type", "err_range")


class CarLink(FirmwareLink):
    """The car's firmware link: :class:`FirmwareLink` whose counters also carry the firmware's own
    receive errors (``fw_err_crc`` ...), so the fleet view sees both ends of a bad cable."""

    def stats(self) -> dict[str, int]:
        out = super().stats()
        tel = self.telemetry
        if tel is not None:
            out.update({f"fw_{name}": int(getattr(tel, name)) for name in FW_LINK_ERRORS})
        return out


def make_link(cfg: CarConfig) -> FirmwareLink:
    s = cfg.serial
    params = LinkParams(kp_milli=s.kp_milli, watchdog_ms=s.watchdog_ms, telemetry_hz=s.telemetry_hz,
                        ack_timeout_s=s.ack_timeout_s,
                        # lockstep: one request only (the firmware cannot answer before every car has
                        # joined, and a resend on a wall-clock timeout would make the byte stream vary)
                        # (on a simulated line with bit errors a hello can be lost: ask again soon)
                        hello_timeout_s=cfg.service.sim_timeout_s * 12
                        if cfg.service.clock == "sim" and not cfg.service.sim_telemetry_grace_s
                        else s.hello_timeout_s,
                        hello_attempts=0 if cfg.service.clock == "sim" else 4,
                        reconnect_period_s=s.reconnect_period_s,
                        # the wheel calibration, in every handshake (the nominal wheel without one: a
                        # firmware left calibrated by an earlier run is reset); handshake_messages()
                        wheels=wheels_message(cfg.calibration))
    # only ever the device first opened: a lost port's name may come back as another device
    return CarLink(PortOpener(s.port, s.baud), params)


class StartupError(RuntimeError):
    """The car cannot start as configured (its map or road, or its id is taken); says which."""


def check_startup(cfg: CarConfig) -> None:
    """Before opening anything: the map loads and has the car's road and lane."""
    try:
        city = load_map(cfg.map.name)
    except (OSError, ValueError) as exc:
        raise StartupError(f"map.name {cfg.map.name!r}: {exc}") from exc
    try:
        road = city.road(cfg.map.road)
    except ValueError as exc:  # MapError names the roads it has
        raise StartupError(f"map.road: {exc}") from exc
    if cfg.map.route:
        try:
            route = city.route(cfg.map.route)
        except ValueError as exc:  # RouteError names the routes it has
            raise StartupError(f"map.route: {exc}") from exc
        if not 0 <= cfg.map.start_station_m <= route.length_m:
            raise StartupError(f"map.start_station_m {cfg.map.start_station_m} is off route {route.id!r} "
                               f"(0 .. {route.length_m:.3f} m)")
    elif not 0 <= cfg.map.start_station_m <= road.length_m:
        raise StartupError(f"map.start_station_m {cfg.map.start_station_m} is off road {road.id!r} "
                           f"(0 .. {road.length_m:.3f} m)")
    if cfg.firmware.auto_flash:
        if cfg.service.clock == "sim":
            raise StartupError("firmware.auto_flash needs the wall clock (a lockstep simulation cannot flash)")
        if not firmware_hex(cfg).is_file():
            raise StartupError(f"firmware.hex: {firmware_hex(cfg)} does not exist (auto_flash needs the .hex)")
    expected_build_id(cfg)  # a build_id file that is not one is refused now


def firmware_hex(cfg: CarConfig) -> Path:
    """The .hex this Pi holds for its car (firmware.hex, default the checkout's build)."""
    from pi_runtime.flash import DEFAULT_HEX

    return Path(cfg.firmware.hex) if cfg.firmware.hex else DEFAULT_HEX


def expected_build_id(cfg: CarConfig) -> int | None:
    """The build id the firmware must report: ``firmware.build_id``, else the ``build_id`` file the
    firmware Makefile writes next to the .hex; None when neither exists (nothing is compared)."""
    explicit = cfg.firmware.expected_build_id()
    if explicit is not None:
        return explicit
    f = firmware_hex(cfg).parent / "build_id"
    try:
        text = f.read_text().strip()
    except OSError:
        return None
    try:
        value = int(text, 16)
    except ValueError:
        value = -1
    if not 0 <= value <= 0xFFFFFFFF:
        raise StartupError(f"{f}: {text!r} is not a build id (expected e.g. 0x23805b92; rebuild the firmware)")
    return value


Flasher = Callable[..., Any]


def ensure_firmware(cfg: CarConfig, link: FirmwareLink, expected: int, *, flasher: Flasher | None = None,
                    connect_timeout_s: float = 3.0) -> tuple[FirmwareLink, str]:
    """``firmware.auto_flash``: once the firmware has said hello, flash the .hex if its build id is
    not the expected one (enter_bootloader over the link, then avrdude: :func:`pi_runtime.flash.flash`)
    and reconnect. Returns the link to use and a note for the refusal if the build still differs."""
    if not link.wait_connected(connect_timeout_s):
        return link, ""  # no firmware answering yet: the service reports the link, nothing to flash
    got = build_id_of(link.fw_version)
    if got == expected or (got == 0 and cfg.firmware.allow_unversioned):
        return link, ""
    hex_path = firmware_hex(cfg)
    log.warning("firmware %s is not the build %08x of %s: flashing it (firmware.auto_flash)", link.fw_version,
                expected, hex_path)
    link.close()  # the port is exclusive: the flasher opens it for enter_bootloader
    if flasher is None:
        from pi_runtime.flash import flash as flasher
    note = ""
    try:
        flasher(None, hex_path, via_link=cfg.serial.port, boot_port=cfg.firmware.boot_port or None,
                boot_glob=cfg.firmware.boot_glob, timeout_s=cfg.firmware.flash_timeout_s)
    except Exception as exc:  # FlashError (and its exit codes), or avrdude's own failure
        note = f"auto_flash failed: {exc}"
        log.error("%s", note)
    else:
        note = "auto_flash wrote it, yet the firmware still reports another build"
    fresh = make_link(cfg)
    fresh.start()
    fresh.wait_connected(connect_timeout_s)
    return fresh, note


def open_session(make_conf: Callable[[], Any], stop: threading.Event, endpoints: list[str],
                 attempt_s: float = 2.0) -> Any | None:
    """Open the Zenoh client session, retrying until the router answers or ``stop`` is set.

    One bounded attempt at a time (not Zenoh's retry-forever open), and a warning per attempt, so
    an unreachable router is visible in the journal. Each attempt runs on a helper thread while this
    one watches ``stop``: a stop during an attempt returns at once (the attempt's session, if it
    opens after all, is closed). None if stopped first."""
    import zenoh

    t0 = time.monotonic()
    while not stop.is_set():
        conf = make_conf()
        conf.insert_json5("connect/timeout_ms", str(int(attempt_s * 1000)))
        conf.insert_json5("connect/exit_on_failure", "true")
        box: dict[str, Any] = {}  # "out": the session or the ZError; "abandoned": the stop came first
        lock = threading.Lock()
        done = threading.Event()

        def attempt(conf: Any = conf, box: dict[str, Any] = box, lock: threading.Lock = lock,
                    done: threading.Event = done) -> None:
            try:
                out: Any = zenoh.open(conf)
            except zenoh.ZError as exc:
                out = exc
            with lock:
                box["out"] = out
                abandoned = box.get("abandoned", False)
            done.set()
            if abandoned and not isinstance(out, Exception):
                out.close()  # opened after the stop: nobody will use it

        threading.Thread(target=attempt, name="zenoh-open", daemon=True).start()
        while not done.wait(0.05) and not stop.is_set():
            pass
        with lock:
            out = box.get("out")
            if stop.is_set():
                box["abandoned"] = True
        if stop.is_set():
            if out is not None and not isinstance(out, Exception):
                out.close()
            return None
        if not isinstance(out, Exception):
            return out
        result = out
        log.warning("router %s unreachable for %.0f s (%s); retrying", ", ".join(endpoints),
                    time.monotonic() - t0, str(result).split(" at /", 1)[0])
        stop.wait(0.2)
    return None


def refuse_duplicate_id(session: Any, car_id: str, timeout_s: float = 1.0) -> None:
    """Raise StartupError if a car with this id is already alive on the router: two cars with one
    id would take each other's poses and queue places (one reached 0.6 m/s against v_max 0.4)."""
    replies = list(session.liveliness().get(z.key_liveliness(car_id), timeout=timeout_s))
    if any(r.ok is not None for r in replies):
        raise StartupError(f"car id {car_id!r} is already alive on the router (another car or process has it); "
                           "give every car its own id")


def run(cfg: CarConfig, stop: threading.Event | None = None, *, flasher: Flasher | None = None) -> int:
    """Run one car until ``stop`` is set (or SIGTERM); returns the exit code (``flasher``: what
    firmware.auto_flash calls, :func:`pi_runtime.flash.flash` by default)."""
    stop = stop or threading.Event()
    # one worker per Zenoh pool (service.CAR_ZENOH_RUNTIME: why), before the first session opens
    os.environ.setdefault("ZENOH_RUNTIME", CAR_ZENOH_RUNTIME)
    try:
        check_startup(cfg)
    except StartupError as exc:
        log.error("%s", exc)
        return 2
    expected = expected_build_id(cfg)
    link = make_link(cfg)

    def make_conf() -> Any:
        return z.make_config("client", connect=list(cfg.zenoh.connect), lease_ms=cfg.zenoh.lease_ms,
                             keep_alive=cfg.zenoh.keep_alive, tls=cfg.security.tls())

    try:
        make_conf()  # an endpoint that cannot be one is refused now, naming it
    except ValueError as exc:
        log.error("zenoh.connect: %s", exc)
        return 2
    links = [link]
    # a stop (a signal) halts the link at once: no port re-opened, no wait for the firmware
    threading.Thread(target=lambda: stop.wait() and links[-1].halt(), name="halt-on-stop", daemon=True).start()
    link.start()
    flash_note = ""
    if cfg.firmware.auto_flash and expected is not None:
        link, flash_note = ensure_firmware(cfg, link, expected, flasher=flasher)
        links.append(link)
        if stop.is_set():
            link.halt()
    code = 0
    try:
        session = open_session(make_conf, stop, list(cfg.zenoh.connect))
        if session is None:
            log.info("stopped before the router answered")
            return 0
        with session:
            try:
                refuse_duplicate_id(session, cfg.id)
            except StartupError as exc:
                log.error("%s", exc)
                return 3
            io = ZenohIO(cfg, session)
            # [calibration] (udssc calibrate) applied between the controller and the firmware and poses
            svc = CalibratedService(cfg, link, publish=io.publish, expected_build_id=expected,
                                    firmware_hex=str(firmware_hex(cfg)), firmware_note=flash_note)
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
                faulted = svc.state == "fault"  # (shutdown() leaves every car "stopped")
                svc.shutdown()
                est = svc.last_estimate
                if est is not None:  # the final state (stopped: shutdown) for the fleet view
                    svc.publish_telemetry(svc.clock() if cfg.service.clock == "wall" else est.t_s)
                io.close()
            if faulted:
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
    StopSignals(stop, CAR_STOP_GRACE_S).on_stop(lambda: notify("STOPPING=1")).install()
    return run(cfg, stop)


if __name__ == "__main__":
    sys.exit(main())

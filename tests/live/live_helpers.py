"""Helpers for the live-view tests: publishing real contract messages, decoding Foxglove's
protobuf schemas from their FileDescriptorSet, and the demo's cars on the map."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from mainframe.router import wait_matching
from protocol import zenoh_v1 as z
from protocol.citymap import load_map

CITY = load_map("merge")
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def chromium(width: int = 1600, height: int = 1000, *extra_args: str) -> Any:
    """Headless Debian Chromium through chromedriver (nothing is downloaded), at this window size."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}", "--force-device-scale-factor=1", *extra_args):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(20)
    return driver
ZONE = CITY.merging_zones[0]


class Publisher:
    """Declares one publisher per key and waits for a subscriber before its first put."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self._pubs: dict[str, Any] = {}

    def put(self, key: str, payload: Any) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key)
            assert wait_matching(pub, 5.0), f"no subscriber for {key}"
        pub.put(payload if isinstance(payload, bytes) else z.encode(payload))

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()


def station_pose(car: str, road: str, p: float, t: float) -> z.Pose:
    """A car's Pose at p metres from its control-zone entry (negative: before it)."""
    entry = ZONE.entry_for(road)
    assert entry is not None
    r = CITY.road(road)
    pt = r.point_at(r.normalize(entry.merge_start_m - ZONE.control_length_m + p))
    return z.Pose(car, t, pt.x_m, pt.y_m, math.atan2(math.sin(pt.heading_rad), math.cos(pt.heading_rad)),
                  t_publish_s=t)


def info_for(car: str, road: str, p: float, t: float, **kw: Any) -> z.InfoSet:
    base = dict(car_id=car, t_s=t, road=road, lane=0, zone_id=ZONE.id, region="control", p_m=p, v_mps=0.2,
                queue_i=0, queue_j=0, t0_s=0.0, t_m_s=0.0, t_f_s=0.0, p_ref_m=p, v_ref_mps=0.2, u_ref_mps2=0.0,
                controller="optimal")
    base.update(kw)
    return z.InfoSet(**base)


def telemetry_for(car: str, t: float, **kw: Any) -> z.CarTelemetry:
    base = dict(car_id=car, t_s=t, state="running", stop_reason="", x_m=0.0, y_m=0.0, yaw_rad=0.0, v_mps=0.2,
                pose_fresh=True, link_ok=True, battery_mv=5100, fw_version="1.2.3", sw_version="0.1.0",
                tracking_error_m=0.001, counters={"serial_err_crc": 2, "link_ack_timeout": 1})
    base.update(kw)
    return z.CarTelemetry(**base)


_CLASSES: dict[tuple[bytes, str], Any] = {}


def proto_class(schema_data: bytes, name: str) -> Any:
    """The message class of a protobuf schema given as a FileDescriptorSet (what Foxglove
    advertises and MCAP stores), built with the protobuf runtime, not with foxglove's."""
    key = (bytes(schema_data), name)
    cls = _CLASSES.get(key)
    if cls is None:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        fds = descriptor_pb2.FileDescriptorSet.FromString(bytes(schema_data))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = _CLASSES[key] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return cls


def decode_proto(schema_data: bytes, name: str, data: bytes) -> Any:
    return proto_class(schema_data, name).FromString(bytes(data))


def wait_until(pred: Callable[[], Any], timeout: float = 10.0, interval: float = 0.02) -> Any:
    """Poll ``pred`` until it returns something truthy (bounded wait, not a timed assertion)."""
    deadline = time.monotonic() + timeout
    ev = threading.Event()
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > deadline:
            return got
        ev.wait(interval)


def page_loads(browser: Any, port: int, token: str = "") -> bool:
    """The operator page at this port loads in the browser (False while its server is not up);
    with ``token``, opened as the address the mainframe prints (``#token=…``)."""
    from selenium.webdriver.common.by import By

    try:
        browser.get(f"http://127.0.0.1:{port}/" + (f"#token={token}" if token else ""))
    except Exception:
        return False
    return bool(browser.find_elements(By.ID, "btn-estop"))

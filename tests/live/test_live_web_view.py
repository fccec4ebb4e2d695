"""The operator page as a person sees it, in headless Chromium at 1400 x 900 with ten cars queued
near the merging zone: no label covers another label or another car, the fleet table fits its
panel without a sideways scroll, and a clean start-up's handshake retries are not shown as faults
in red while a fault after the link came up is."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from live_helpers import CITY, Publisher, chromium, info_for, station_pose, telemetry_for, wait_until
from mf_helpers import free_port
from selenium.webdriver.common.by import By

from mainframe.web import OperatorPage
from protocol import zenoh_v1 as z

# five cars on each road, 0.22 m apart (a car is 0.13 m long), the first ones inside the merging zone
CARS = {**{f"m{k + 1}": ("main", 1.2 - 0.22 * k) for k in range(5)},
        **{f"s{k + 1}": ("secondary", 1.1 - 0.22 * k) for k in range(5)}}
STARTUP = {"link_ack_timeout": 1, "link_configure_failed": 1}  # a configure retried while the firmware boots


@pytest.fixture(scope="module")
def small_browser() -> Iterator[Any]:
    driver = chromium(1400, 900)
    yield driver
    driver.quit()


def publish(pub: Publisher, t: float, counters: dict[str, int], **telemetry: Any) -> None:
    for k, (cid, (road, p)) in enumerate(CARS.items()):
        pose = station_pose(cid, road, p, t)
        pub.put(z.key_pose(cid), pose)
        pub.put(z.key_info(cid), info_for(cid, road, p, t, queue_i=k + 1, queue_j=1 + k % 2, t_m_s=11.34 + k))
        pub.put(z.key_telemetry(cid), telemetry_for(cid, t, x_m=pose.x_m, y_m=pose.y_m, counters=counters,
                                                    stop_reason="operator estop (fleet command)", **telemetry))


LAYOUT = """
const rect = (e) => e.getBoundingClientRect();
const labels = [...document.querySelectorAll('#labels text')].filter(t => t.style.display !== 'none' && t.textContent)
  .map(t => ({car: t.dataset.car, r: rect(t)}));
const cars = [...document.querySelectorAll('#cars g.car')].filter(g => g.style.display !== 'none')
  .map(g => ({car: g.dataset.car, r: rect(g.querySelector('rect.body'))}));
const hit = (a, b) => a.left < b.right - 0.5 && b.left < a.right - 0.5 &&
                      a.top < b.bottom - 0.5 && b.top < a.bottom - 0.5;
const over = [];
for (let i = 0; i < labels.length; i++) {
  const a = labels[i];
  for (let j = i + 1; j < labels.length; j++) if (hit(a.r, labels[j].r)) over.push(a.car + '/' + labels[j].car);
  for (const c of cars) if (c.car !== a.car && hit(a.r, c.r)) over.push(a.car + ' on car ' + c.car);
}
const side = document.querySelector('.side');
const table = document.getElementById('fleet');
const ths = [...table.querySelectorAll('th')];
return {labels: labels.length, overlaps: over, sideScroll: side.scrollWidth - side.clientWidth,
        tableRight: rect(table).right, lastHeaderRight: rect(ths[ths.length - 1]).right,
        sideRight: rect(side).right, pageScroll: document.documentElement.scrollWidth - innerWidth};
"""


def row_text(driver: Any, car: str) -> str:
    """The text of a car's fleet-table row, read in one go (the page rebuilds the rows at every push)."""
    return driver.execute_script(
        "const tr = document.querySelector(`#fleet tr[data-car='${arguments[0]}']`); return tr ? tr.innerText : ''",
        car)


def errors_cells(driver: Any) -> dict[str, tuple[str, str, bool]]:
    """Per car: (link errors shown, start-up errors shown, in red) of the fleet table's link-errors cell."""
    return {k: tuple(v) for k, v in driver.execute_script("""
        const out = {};
        for (const tr of document.querySelectorAll('#fleet tbody tr')) {
          const td = tr.children[7];
          out[tr.dataset.car] = [td.dataset.errors, td.dataset.startup, td.classList.contains('bad')];
        }
        return out;""").items()}


@pytest.mark.timeout(120)
def test_ten_cars_near_the_zone_are_readable_at_1400_by_900(router: tuple[Any, str], pub: Publisher,
                                                            small_browser: Any) -> None:
    with OperatorPage(router[0], CITY, port=free_port()) as page:
        small_browser.get(page.url)
        assert wait_until(lambda: small_browser.find_element(By.ID, "conn").get_attribute("data-state") == "up")
        publish(pub, 5.0, STARTUP, link_ok=True)
        assert wait_until(lambda: len(small_browser.find_elements(By.CSS_SELECTOR, "#fleet tbody tr")) == len(CARS),
                          timeout=15, interval=0.1)
        layout = wait_until(lambda: (d := small_browser.execute_script(LAYOUT)) and d["labels"] == len(CARS) and d,
                            timeout=10)
        assert layout["overlaps"] == [], layout["overlaps"]
        assert layout["sideScroll"] <= 0 and layout["pageScroll"] <= 0, layout
        assert layout["lastHeaderRight"] <= layout["sideRight"] + 0.5, layout  # "stop reason" is not cut off
        labels = small_browser.execute_script(
            "return Object.fromEntries([...document.querySelectorAll('#labels text')]"
            ".map(t => [t.dataset.car, t.textContent]))")
        assert labels["m3"] == "m3 (3,1) t_m 13.34"  # every label is whole, only moved

        # before the handshake completed: the retries are start-up, not faults in red
        cells = wait_until(lambda: (c := errors_cells(small_browser)) and len(c) == len(CARS) and c)
        assert all(v == ("0", "2", False) for v in cells.values()), cells
        assert "+2 at start" in row_text(small_browser, "m1")
        # the link came up (one handshake): still nothing red
        publish(pub, 6.0, {**STARTUP, "link_handshakes": 1}, link_ok=True, battery_mv=5000)
        assert wait_until(lambda: "5.00 V" in row_text(small_browser, "m1"))
        assert all(v == ("0", "2", False) for v in errors_cells(small_browser).values())
        # a real fault afterwards: one more ack timeout is a link error, in red
        publish(pub, 7.0, {**STARTUP, "link_handshakes": 1, "link_ack_timeout": 2}, link_ok=True)
        assert wait_until(lambda: errors_cells(small_browser).get("m1") == ("1", "2", True))

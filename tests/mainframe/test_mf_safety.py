"""Safety monitor: one event per pair per episode, with hysteresis."""

from __future__ import annotations

from mainframe.config import SafetyConfig
from mainframe.safety import SafetyMonitor


def kinds(events: list) -> list[tuple[str, str, str]]:
    return [(e.kind, e.car_a, e.car_b) for e in events]


def test_that_a_near_miss_is_reported_once_per_episode() -> None:
    m = SafetyMonitor(SafetyConfig(collision_m=0.10, near_miss_m=0.15, clear_margin_m=0.02))
    assert m.step(0.0, {"a": (0.0, 0.0), "b": (0.5, 0.0)}) == []
    assert kinds(m.step(0.1, {"a": (0.0, 0.0), "b": (0.14, 0.0)})) == [("near_miss", "a", "b")]
    for k in range(10):  # noise around the threshold inside the hysteresis band: no new event
        assert m.step(0.2 + k * 0.01, {"a": (0.0, 0.0), "b": (0.149 + 0.002 * (k % 2) * 5, 0.0)}) == []
    assert m.step(0.4, {"a": (0.0, 0.0), "b": (0.2, 0.0)}) == []  # clear: episode ends
    assert kinds(m.step(0.5, {"a": (0.0, 0.0), "b": (0.12, 0.0)})) == [("near_miss", "a", "b")]


def test_that_a_collision_is_reported_once_even_after_a_near_miss() -> None:
    m = SafetyMonitor(SafetyConfig())
    m.step(0.0, {"a": (0.0, 0.0), "b": (0.12, 0.0), "c": (3.0, 3.0)})
    ev = m.step(0.1, {"a": (0.0, 0.0), "b": (0.05, 0.0), "c": (3.0, 3.0)})
    assert kinds(ev) == [("collision", "a", "b")]
    assert ev[0].distance_m == 0.05
    assert m.step(0.2, {"a": (0.0, 0.0), "b": (0.04, 0.0), "c": (3.0, 3.0)}) == []


def test_that_an_occluded_car_does_not_restart_the_episode() -> None:
    m = SafetyMonitor(SafetyConfig())
    assert len(m.step(0.0, {"a": (0.0, 0.0), "b": (0.05, 0.0)})) == 2  # near miss + collision at once
    assert m.step(0.1, {"a": (0.0, 0.0)}) == []
    assert m.step(0.2, {"a": (0.0, 0.0), "b": (0.05, 0.0)}) == []


def test_that_the_close_pairs_are_those_of_the_full_distance_matrix() -> None:
    # the sweep along x measures few pairs: the same pairs, distances and order as every pair measured
    import math
    import random

    from mainframe.safety import _close_pairs

    rng = random.Random(4)
    for trial in range(200):
        n = rng.randint(0, 40)
        spread = rng.choice([0.3, 1.0, 4.0])
        ids = sorted(f"c{k}" for k in range(n))
        positions = {c: (rng.uniform(0, spread), rng.uniform(0, spread)) for c in ids}
        if trial % 5 == 0 and n >= 2:  # same x, or exactly the clear distance apart
            positions[ids[1]] = (positions[ids[0]][0], positions[ids[0]][1] + 0.17 * (trial % 2))
        want = {}
        for a in range(n):
            for b in range(a + 1, n):
                (xa, ya), (xb, yb) = positions[ids[a]], positions[ids[b]]
                d = math.hypot(xa - xb, ya - yb)
                if d < 0.17:
                    want[(ids[a], ids[b])] = d
        got = _close_pairs(ids, positions, 0.17)
        assert list(got.items()) == list(want.items())

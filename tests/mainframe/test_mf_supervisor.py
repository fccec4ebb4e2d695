"""What the mainframe measures and relays to each car (Observed), and its supervisor: an information
set that disagrees with motion capture makes its car untrusted, named to every car and in a safety
event; agreeing again makes it trusted. Times from the future and oversized payloads are refused."""

from __future__ import annotations

import pytest

from mainframe.config import config_from_dict
from mainframe.core import MainframeCore
from protocol.citymap import load_map
from protocol.zenoh_v1 import InfoSet, Observed, SafetyEvent

CITY = load_map("merge")
MAIN = CITY.road("main")


def _core(**coordinator: object) -> MainframeCore:
    cfg = config_from_dict({"map": "merge", "clock": "sim", "router": {"listen": ["tcp/127.0.0.1:0"]},
                            "poses": {"source": "sim"}, "coordinator": {"seed": 1, **coordinator}})
    return MainframeCore(cfg, CITY)


def _capture(core: MainframeCore, car: str, s_m: float, t_s: float) -> None:
    p = MAIN.point_at(MAIN.normalize(s_m))
    core.on_mocap(car, t_s, p.x_m, p.y_m, p.heading_rad)


def _info(car: str, t_s: float, d_m: float, v_mps: float) -> InfoSet:
    return InfoSet(car, t_s, "main", 0, "merge1", "approach", d_m - 0.5, v_mps, 0, 0, 0.0, 0.0, 0.0,
                   route="main", d_m=d_m)


def _drive(core: MainframeCore, seconds: float, cars: dict[str, tuple[float, float, float | None]],
           t0: float = 0.0) -> list:
    """Each car at (start station, true speed, the speed it claims: None = the truth) for ``seconds``,
    captured at 100 Hz, claiming where it is at 50 Hz (a liar: where it would be at its claimed speed)."""
    out = []
    for k in range(round(seconds / 0.02)):
        t = t0 + 0.02 * (k + 1)
        for car, (s0, v, claim) in cars.items():
            for tc in (t - 0.01, t):
                _capture(core, car, s0 + v * (tc - t0), tc)
            said = v if claim is None else claim
            core.on_info(_info(car, t, MAIN.normalize(s0 + said * (t - t0)), said), t)
        out.extend(core.step(t))
    return out


def test_that_each_car_gets_the_measured_cars_around_it_nearest_first_with_their_speeds() -> None:
    core = _core(observed_radius_m=1.5)
    out = _drive(core, 0.5, {"a": (0.2, 0.3, None), "b": (0.8, 0.2, None), "c": (1.2, 0.0, None),
                             "far": (3.5, 0.0, None)})
    last = {o.car_id: o for o in out if isinstance(o, Observed)}
    assert [c.car_id for c in last["a"].cars] == ["b", "c"]  # "far" is out of reach; never itself
    speeds = {c.car_id: c.v_mps for c in last["a"].cars}
    assert speeds["b"] == pytest.approx(0.2, abs=0.01) and speeds["c"] == pytest.approx(0.0, abs=0.01)
    assert last["a"].untrusted == ()
    assert "far" in last and all(c.car_id != "far" for c in last["b"].cars)


def test_that_a_car_lying_about_its_speed_and_place_is_named_untrusted_within_a_second() -> None:
    core = _core()
    # "liar" has stopped but says it keeps driving at 0.25 m/s
    out = _drive(core, 2.0, {"honest": (0.2, 0.3, None), "liar": (1.5, 0.0, 0.25)})
    events = [e for e in out if isinstance(e, SafetyEvent) and e.kind == "untrusted"]
    assert [e.car_a for e in events] == ["liar"]
    assert events[0].t_s <= 1.0 and "motion capture" in events[0].detail
    observed = [o for o in out if isinstance(o, Observed)]
    assert observed[-1].untrusted == ("liar",)
    assert core.supervisor.counters["supervisor_untrusted"] == 1
    # telling the truth again for restore_s: trusted again
    out = _drive(core, 4.0, {"honest": (0.8, 0.0, None), "liar": (1.5, 0.0, None)}, t0=2.0)
    assert [e.kind for e in out if isinstance(e, SafetyEvent)] == ["trusted"]
    assert [o for o in out if isinstance(o, Observed)][-1].untrusted == ()


def test_that_an_honest_fleet_is_never_flagged() -> None:
    core = _core()
    out = _drive(core, 5.0, {f"c{k}": (0.6 * k, 0.05 * k, None) for k in range(6)})
    assert not [e for e in out if isinstance(e, SafetyEvent)]
    assert core.supervisor.counters["supervisor_checks"] > 1000


def test_that_an_information_set_from_the_future_is_refused_and_does_not_freeze_the_digest() -> None:
    core = _core()
    core.on_info(_info("a", 1e12, 0.5, 0.2), 1.0)
    assert core.counters["info_from_future"] == 1
    core.on_info(_info("a", 1.0, 0.5, 0.2), 1.0)
    core.on_info(_info("a", 1.5, 0.6, 0.2), 1.5)
    digest = next(m for m in core.step(1.5) if type(m).__name__ == "InfoDigest")
    assert [i.t_s for i in digest.infos] == [1.5]

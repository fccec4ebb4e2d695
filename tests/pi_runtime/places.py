"""Where a car on one road of a map is: its place on the road's own route (what the car computes)."""

from __future__ import annotations

from pi_runtime.path import Path
from protocol.citymap import CityMap, ZonePos, load_map
from protocol.zenoh_v1 import InfoSet


def road_place(cmap: CityMap, road_id: str, s_m: float) -> ZonePos | None:
    """The zone pass a car at station ``s_m`` of ``road_id`` deals with (:meth:`Path.zone_at`)."""
    return Path(cmap, cmap.road_route(road_id)).zone_at(s_m)


def road_info_place(cmap: CityMap, road_id: str, p_m: float) -> tuple[str, float]:
    """(route, d_m) an information set of a car ``p_m`` from its road's control-zone entry names
    (where a real car says it is: its road's own route and its station on it)."""
    route = cmap.road_route(road_id)
    entry = cmap.zone_passes(route)[0].control_start_m
    return route.id, route.normalize(entry + p_m)


MERGE_MAP = load_map("merge")


def road_info(car_id: str, road_id: str, region: str, p_m: float, v_mps: float, *, t_m_s: float = 0.0,
              t_s: float = 10.0, queue: tuple[int, int] = (1, 1), t0_s: float = 0.0, cmap: CityMap = MERGE_MAP
              ) -> InfoSet:
    """The information set a car on one road of ``cmap`` publishes at ``p_m`` from its road's
    control-zone entry: its road's own route and its station on it, as a real car says."""
    route, d_m = road_info_place(cmap, road_id, p_m)
    zone_id = cmap.zone_passes(route)[0].zone.id
    return InfoSet(car_id, t_s, road_id, 0, zone_id, region, p_m, v_mps, queue[0], queue[1], t0_s,  # type: ignore[arg-type]
                   t_m_s, 0.0, route=route, d_m=d_m)

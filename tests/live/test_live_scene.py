"""The scene (pure): modes, the map and the cars as Foxglove well-known messages, decoded back with
the protobuf runtime from the schema each message carries; and recordings that open as a scene."""

from __future__ import annotations

import json
import math
import time

import pytest
from live_helpers import CITY, ZONE, decode_proto, info_for, station_pose, telemetry_for

from mainframe.live import LAYOUT_PATH, layout_text, parse_host_port
from mainframe.scene import (
    CAR_SIZE_M,
    TOPIC_CARS,
    TOPIC_MAP,
    TOPIC_TF,
    TOPIC_ZONES,
    CityState,
    SceneFeed,
    car_mode,
    decode_sample,
    link_errors,
    map_json,
    reference_p,
    reference_point,
    topic_speed,
)
from protocol import zenoh_v1 as z


@pytest.mark.parametrize(("info_kw", "tel_state", "alive", "mode"), [
    (None, None, None, "unknown"),
    ({"region": "approach", "p_m": -0.5}, "running", None, "cruise"),
    ({"t_m_s": 12.0}, "running", None, "profile"),
    ({"region": "merge", "p_m": 1.1, "t_m_s": 12.0}, None, None, "profile"),
    ({"u_ref_mps2": -0.1}, "running", None, "yield"),  # in the control zone, no plan yet, slowing
    ({"t_m_s": 12.0, "v_ref_mps": 0.0}, "running", None, "yield"),  # holding before the zone
    ({"t_m_s": 12.0, "u_ref_mps2": -0.3}, "running", None, "brake"),  # the rear-end monitor at u_min
    ({"t_m_s": 12.0}, "stopping", None, "brake"),
    ({"t_m_s": 12.0}, "stopped", None, "stopped"),
    ({"t_m_s": 12.0}, "idle", None, "stopped"),
    ({"t_m_s": 12.0}, "running", False, "stopped"),
])
def test_car_mode(info_kw: dict | None, tel_state: str | None, alive: bool | None, mode: str) -> None:
    info = info_for("m1", "main", 0.4, 10.0, **info_kw) if info_kw is not None else None
    tel = telemetry_for("m1", 10.0, state=tel_state) if tel_state else None
    assert car_mode(info, tel, alive) == mode


def test_decode_sample_counts_bad_input_and_a_forged_id() -> None:
    stats = z.DecodeStats()
    assert decode_sample("udssc/v1/pose/m1", z.encode(station_pose("m1", "main", 0.0, 1.0)), stats) is not None
    assert decode_sample("udssc/v1/pose/m1", b"{not json", stats) is None
    assert decode_sample("udssc/v1/pose/m1", z.encode(station_pose("m2", "main", 0.0, 1.0)), stats) is None
    assert decode_sample("udssc/v1/sim/mocap/m1", b"whatever", stats) is None  # not shown: not counted
    assert stats.ok == 1 and stats.rejected == {"json": 1, "key": 1}


def test_link_errors_sums_the_link_counters() -> None:
    tel = telemetry_for("m1", 1.0, counters={"serial_err_crc": 2, "link_ack_timeout": 1, "link_nack_bad_length": 4,
                                             "link_rx_telemetry": 900, "ticks": 10})
    assert link_errors(tel) == 7 and link_errors(None) == 0


def test_map_scene_draws_every_road_and_zone() -> None:
    feed = SceneFeed(CITY)
    [m] = feed.due(1_000_000_000)
    assert (m.topic, m.schema_name, m.schema_encoding, m.message_encoding) == \
        (TOPIC_MAP, "foxglove.SceneUpdate", "protobuf", "protobuf")
    scene = decode_proto(m.schema_data, m.schema_name, m.data)
    ids = {e.id for e in scene.entities}
    assert ids == {f"road/{r}" for r in CITY.roads} | {f"zone/{zn.id}" for zn in CITY.merging_zones}
    zone = next(e for e in scene.entities if e.id == f"zone/{ZONE.id}")
    assert len(zone.lines) == 2 * len(ZONE.entries)  # control + merging outline on each road
    assert all(e.frame_id == "city" for e in scene.entities)
    # the merging zone's outline on the main road surrounds the road's centre there
    entry = ZONE.entry_for("main")
    mid = CITY.road("main").point_at(entry.merge_start_m + ZONE.length_m / 2)
    merge_line = zone.lines[1]
    d = min(math.hypot(p.x - mid.x_m, p.y - mid.y_m) for p in merge_line.points)
    assert d == pytest.approx(CITY.lane_width_m / 2, abs=0.02)
    assert feed.due(2_000_000_000) == []  # static: again only after map_period_s


def _feed_car(feed: SceneFeed, t_ns: int, *, p: float = 0.4, **info_kw: object) -> list:
    pose = station_pose("m1", "main", p, t_ns / 1e9)
    out = feed.ingest(z.key_pose("m1"), z.encode(pose), t_ns)
    out += feed.ingest(z.key_info("m1"), z.encode(info_for("m1", "main", p, t_ns / 1e9, **info_kw)), t_ns)
    out += feed.ingest(z.key_telemetry("m1"), z.encode(telemetry_for("m1", t_ns / 1e9)), t_ns)
    return out + feed.due(t_ns)


def test_a_car_is_a_box_in_its_frame_with_a_label_a_transform_and_its_virtual_robot() -> None:
    feed = SceneFeed(CITY)
    t_ns = 5_000_000_000
    out = _feed_car(feed, t_ns, p=0.4, p_ref_m=0.45, queue_i=2, queue_j=1, t_m_s=7.25)
    by_topic = {m.topic: m for m in out}
    assert set(by_topic) == {TOPIC_MAP, TOPIC_TF, TOPIC_CARS, topic_speed("m1")}
    tf = decode_proto(by_topic[TOPIC_TF].schema_data, "foxglove.FrameTransforms", by_topic[TOPIC_TF].data)
    [t] = tf.transforms
    pose = station_pose("m1", "main", 0.4, 5.0)
    assert (t.parent_frame_id, t.child_frame_id) == ("city", "car/m1")
    assert (t.translation.x, t.translation.y) == pytest.approx((pose.x_m, pose.y_m))
    assert 2 * math.atan2(t.rotation.z, t.rotation.w) == pytest.approx(pose.yaw_rad)
    assert t.timestamp.seconds == 5
    cars = decode_proto(by_topic[TOPIC_CARS].schema_data, "foxglove.SceneUpdate", by_topic[TOPIC_CARS].data)
    car = next(e for e in cars.entities if e.id == "car/m1")
    assert car.frame_id == "car/m1" and car.frame_locked
    body = car.cubes[0]
    assert (body.size.x, body.size.y, body.size.z) == pytest.approx(CAR_SIZE_M)
    assert (body.color.r, body.color.g, body.color.b) == pytest.approx((0.20, 0.45, 0.95))  # profile
    assert car.texts[0].text.startswith("m1 (2, 1) t_m 7.25 s") and "profile" in car.texts[0].text
    ref = next(e for e in cars.entities if e.id == "ref/m1")
    want = reference_point(CITY, info_for("m1", "main", 0.4, 5.0, p_ref_m=0.45))
    assert ref.frame_id == "city"
    assert (ref.spheres[0].pose.position.x, ref.spheres[0].pose.position.y) == pytest.approx(want[:2])
    speed = json.loads(by_topic[topic_speed("m1")].data)
    assert speed["v_mps"] == 0.2 and speed["v_ref_mps"] == 0.2 and by_topic[topic_speed("m1")].schema_name == \
        "udssc.speed/1"


def test_the_virtual_robot_is_carried_to_the_cars_newest_time() -> None:
    info = info_for("m1", "main", 0.4, 10.0, p_ref_m=0.4, v_ref_mps=0.2, u_ref_mps2=0.0)
    assert reference_p(info) == 0.4 and reference_p(info, 9.0) == 0.4  # never backwards
    assert reference_p(info, 10.5) == pytest.approx(0.5)
    assert reference_p(info, 30.0) == pytest.approx(0.4 + 0.2 * 1.5)  # at most MAX_REF_AHEAD_S
    braking = info_for("m1", "main", 0.4, 10.0, p_ref_m=0.4, v_ref_mps=0.2, u_ref_mps2=-0.3)
    assert reference_p(braking, 11.5) == pytest.approx(0.4 + 0.2 ** 2 / (2 * 0.3))  # it stops, then stays
    st = CityState(CITY)
    st.apply(info)
    st.apply(station_pose("m1", "main", 0.5, 10.5))
    assert st.cars["m1"].reference(CITY) == pytest.approx(reference_point(CITY, info, 10.5))


def test_updates_are_throttled_and_only_sent_when_something_changed() -> None:
    feed = SceneFeed(CITY, scene_hz=20.0, tf_hz=50.0)
    t0 = 10_000_000_000
    first = _feed_car(feed, t0)
    assert {m.topic for m in first} >= {TOPIC_CARS, TOPIC_TF}
    soon = _feed_car(feed, t0 + 10_000_000)  # 10 ms later: only the speed sample
    assert [m.topic for m in soon] == [topic_speed("m1")]
    later = feed.due(t0 + 60_000_000)  # the held changes, once the period has passed
    assert {m.topic for m in later} == {TOPIC_CARS, TOPIC_TF}
    assert feed.due(t0 + 200_000_000) == []  # nothing changed since


def test_only_the_newest_pose_of_a_car_is_decoded_per_period() -> None:
    feed = SceneFeed(CITY, scene_hz=20.0, tf_hz=50.0)
    t0 = 1_000_000_000
    feed.due(t0)
    for k in range(10):  # 100 Hz for 20 ms: one transform period
        feed.ingest(z.key_pose("m1"), z.encode(station_pose("m1", "main", 0.1 + 0.002 * k, 1.0 + 0.001 * k)),
                    t0 + k * 2_000_000)
    [tf] = [m for m in feed.due(t0 + 20_000_000) if m.topic == TOPIC_TF]
    assert feed.stats.ok == 1  # nine poses were never decoded
    last = station_pose("m1", "main", 0.1 + 0.002 * 9, 1.009)
    [t] = decode_proto(tf.schema_data, tf.schema_name, tf.data).transforms
    assert (t.translation.x, t.translation.y) == pytest.approx((last.x_m, last.y_m))


def test_queue_and_safety_events_are_drawn_in_the_zones_scene() -> None:
    feed = SceneFeed(CITY)
    t_ns = 3_000_000_000
    _feed_car(feed, t_ns)
    feed.ingest(z.key_pose("s1"), z.encode(station_pose("s1", "secondary", 0.9, 3.0)), t_ns)
    q = z.QueueSnapshot(ZONE.id, 3.0, 4, (z.QueueEntry("m1", 1, 1, "main", 1.0), z.QueueEntry("s1", 2, 2,
                                                                                                "secondary", 2.0)))
    feed.ingest(z.key_queue(ZONE.id), z.encode(q), t_ns)
    feed.ingest(z.KEY_SAFETY_EVENTS, z.encode(z.SafetyEvent("near_miss", 3.0, "m1", "s1", 0.12)), t_ns)
    [m] = [m for m in feed.due(t_ns + 100_000_000) if m.topic == TOPIC_ZONES]
    scene = decode_proto(m.schema_data, m.schema_name, m.data)
    queue = next(e for e in scene.entities if e.id == f"queue/{ZONE.id}")
    assert "1. m1 j=1" in queue.texts[0].text and "2. s1 j=2" in queue.texts[0].text
    [safety] = [e for e in scene.entities if e.id.startswith("safety/")]
    assert "near_miss m1-s1" in safety.texts[0].text and safety.lifetime.seconds <= 5


def test_state_json_has_what_the_page_shows() -> None:
    st = CityState(CITY)
    st.apply(station_pose("m1", "main", 0.2, 1.0))
    st.apply(info_for("m1", "main", 0.2, 1.0, queue_i=1, queue_j=1))
    st.apply(telemetry_for("m1", 1.0))
    st.apply(z.FleetStatus(1.0, (z.FleetCar("m1", True, "1.2.3", "0.1.0", 5100, "running", 1.0),)))
    for _ in range(3):  # send_command's repeats are one command
        st.apply(z.FleetCommand("estop", 1.0, "operator page", "", 42), 0, z.key_fleet_cmd(None))
    assert len(st.to_json()["commands"]) == 1
    [car] = json.loads(json.dumps(st.to_json()))["cars"]
    assert car["id"] == "m1" and car["alive"] and car["battery_mv"] == 5100 and car["link_errors"] == 3
    assert car["queue_i"] == 1 and car["ref"] is not None and car["source"] == "pose"
    m = map_json(CITY)
    assert {r["id"] for r in m["roads"]} == set(CITY.roads) and m["zones"][0]["id"] == ZONE.id


def test_recording_opens_as_a_scene(tmp_path, router, client) -> None:
    """The recorder with a city map (what ``udssc sim merge`` records): the same file holds the
    contract's JSON, read back by the existing readers, and the scene's well-known schemas."""
    from mcap.reader import make_reader

    from mainframe.recorder import Recorder, iter_recorded_poses, read_messages
    from mainframe.router import wait_matching

    path = tmp_path / "run.mcap"
    samples = []
    for k in range(40):
        t = 1.0 + 0.01 * k
        samples.append((z.key_pose("m1"), z.encode(station_pose("m1", "main", 0.2 + 0.002 * k, t))))
        if k % 2 == 0:
            samples.append((z.key_info("m1"), z.encode(info_for("m1", "main", 0.2 + 0.002 * k, t))))
    samples.append((z.key_info("m1"), b"garbage"))
    with Recorder(router[0], path, city=CITY) as rec:
        pubs = {key: client.declare_publisher(key) for key, _ in samples}
        assert all(wait_matching(p, 5.0) for p in pubs.values())
        for key, data in samples:
            pubs[key].put(data)
            time.sleep(0.005)  # 5 ms of log time per sample: the scene is throttled by it
        assert rec.wait_received(len(samples), 10.0)
    assert rec.stats is not None and rec.stats.written == rec.stats.received == len(samples)
    assert rec.scene_written > 0 and rec.write_errors == 0
    with path.open("rb") as f:
        reader = make_reader(f)
        by_topic: dict[str, list] = {}
        for schema, ch, msg in reader.iter_messages():
            by_topic.setdefault(ch.topic, []).append((schema, msg))
    assert {TOPIC_MAP, TOPIC_CARS, TOPIC_TF, topic_speed("m1")} <= set(by_topic)
    schema, msg = by_topic[TOPIC_CARS][-1]
    assert (schema.name, schema.encoding) == ("foxglove.SceneUpdate", "protobuf")
    assert any(e.id == "car/m1" for e in decode_proto(schema.data, schema.name, msg.data).entities)
    # the existing readers still see exactly the contract's samples
    assert len(list(read_messages(path, ("udssc/v1/pose/*",)))) == 40
    assert len(list(iter_recorded_poses(path))) == 40


def test_the_shipped_layout_is_generated() -> None:
    assert LAYOUT_PATH.read_text() == layout_text(CITY), "run: python -m mainframe.live --layout"
    layout = json.loads(LAYOUT_PATH.read_text())
    three_d = layout["configById"]["3D!udssc-city"]
    assert set(three_d["topics"]) == {TOPIC_MAP, TOPIC_CARS, TOPIC_ZONES} and three_d["followTf"] == "city"
    values = {p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])}
    assert {"/car/m1/speed.v_mps", "/car/s5/speed.v_ref_mps"} <= values


@pytest.mark.parametrize(("text", "want"), [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                            ("[::1]:8765", ("::1", 8765)), (":0", ("127.0.0.1", 0))])
def test_parse_host_port(text: str, want: tuple[str, int]) -> None:
    assert parse_host_port(text) == want


@pytest.mark.parametrize("text", ["host:", "abc", "1:70000"])
def test_parse_host_port_refuses(text: str) -> None:
    with pytest.raises(ValueError):
        parse_host_port(text)

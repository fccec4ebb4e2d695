"""Names the bridge and the bag give ROS 2, and the rviz2 file that ships beside the bridge."""

from __future__ import annotations

from pathlib import Path

import pytest
from rclpy.validate_full_topic_name import validate_full_topic_name

from mainframe.ros2 import names
from mainframe.ros2.cli import RVIZ_CONFIG


@pytest.mark.parametrize("car_id", ["m1", "car-07", "07", "_x", "A_b-C9"])
def test_every_valid_car_id_gives_valid_topic_names(car_id: str) -> None:
    for topic in (names.topic_pose(car_id), names.topic_speed(car_id), names.topic_info(car_id),
                  names.topic_queue(car_id), *(names.service_fleet(c) for c in names.FLEET_COMMANDS)):
        validate_full_topic_name(topic)  # raises InvalidTopicNameException
    assert names.car_frame(car_id) == f"{car_id}/base_link"


def test_rviz_config_shows_the_bridge_topics() -> None:
    yaml = pytest.importorskip("yaml")
    cfg = yaml.safe_load(Path(RVIZ_CONFIG).read_text())
    vm = cfg["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == names.FRAME_MAP
    topics = {d["Topic"]["Value"]: d["Topic"] for d in vm["Displays"] if "Topic" in d}
    assert topics[names.TOPIC_MAP_MARKERS]["Durability Policy"] == "Transient Local"  # the map is latched
    assert names.TOPIC_CAR_MARKERS in topics
    assert any(d["Class"] == "rviz_default_plugins/TF" for d in vm["Displays"])

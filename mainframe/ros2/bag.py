"""``udssc record export --ros2 run.mcap``: a recording as a ROS 2 bag (MCAP, ``ros2msg`` + CDR).

The recorder writes the contract's JSON (what was on the wire, JSON Schemas: Foxglove's view);
this writes beside it what ROS 2 tools read: the same topics, types and stamps as the live bridge
(:mod:`mainframe.ros2.messages`), each message CDR-encoded against a ``ros2msg`` schema
(:mod:`mainframe.ros2.msgdefs`), profile ``ros2``. mcap-ros2-support decodes it, and so does
rosbag2's MCAP storage plugin (``ros2 bag info/play``). Needs only mcap-ros2-support (no rclpy).

Times: ``log_time`` is the recording's (the recorder's receive time); header stamps are the
contract's times, simulated seconds in a simulation run, which the bag's ``/clock`` carries
(``ros2 bag play`` it with ``use_sim_time`` nodes). ``/tf`` has one TFMessage per pose (the live
bridge batches a burst), the car markers come at ``cars_hz`` of log time, the map once at the
start. Poses flagged missing/jump are left out as in the bridge.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mainframe import scene
from mainframe.ros2 import messages as rm
from mainframe.ros2 import msgdefs, names
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap, load_map


@dataclass
class ExportStats:
    path: Path
    read: int = 0  # messages read from the recording
    written: int = 0  # ROS 2 messages written
    skipped: int = 0  # recorded samples with no ROS 2 counterpart (sim inputs, commands, scene channels, bad ones)
    topics: Counter[str] = field(default_factory=Counter)


def default_output(path: Path) -> Path:
    """``run.mcap`` -> ``run.ros2.mcap`` beside it."""
    return path.with_name(path.name.removesuffix(".mcap") + ".ros2.mcap")


def export_ros2(src: str | Path, dst: str | Path, *, city: CityMap | None = None, cars_hz: float = 10.0) -> ExportStats:
    """Write ``dst`` from the recording ``src`` (read as :func:`mainframe.recorder.read_messages`
    does, a cut recording up to its last complete chunk). ``city``: the run's map (default merge)."""
    from mcap_ros2.writer import Writer

    from mainframe.recorder import read_messages

    city = city or load_map("merge")
    stats = ExportStats(Path(dst))
    state = scene.CityState(city)
    decode_stats = z.DecodeStats()
    ids = rm.MarkerIds()
    period_ns = round(1e9 / cars_hz)
    last_cars_ns: int | None = None
    with Path(dst).open("wb") as f:
        writer = Writer(f)
        schemas: dict[str, Any] = {}

        def write(topic: str, datatype: str, message: dict, log_ns: int) -> None:
            schema = schemas.get(datatype)
            if schema is None:
                schema = schemas[datatype] = writer.register_msgdef(datatype, msgdefs.definition(datatype))
            writer.write_message(topic, schema, message, log_time=log_ns, publish_time=log_ns)
            stats.written += 1
            stats.topics[topic] += 1

        first = True
        for m in read_messages(src):
            stats.read += 1
            if first:
                write(names.TOPIC_MAP_MARKERS, "visualization_msgs/MarkerArray", rm.map_markers(city), m.log_time_ns)
                first = False
            if m.topic == z.KEY_SIM_CLOCK_MAINFRAME:
                clk = decode_stats.decode(z.SimClock, m.data)
                if clk is None:
                    stats.skipped += 1
                else:
                    write(names.TOPIC_CLOCK, "rosgraph_msgs/Clock", rm.clock(clk), m.log_time_ns)
                continue
            msg = scene.decode_sample(m.topic, m.data, decode_stats)
            if msg is None or isinstance(msg, z.FleetCommand | z.CarTelemetry):
                if msg is None:
                    stats.skipped += 1
                else:
                    state.apply(msg, m.log_time_ns, m.topic)
                continue
            state.apply(msg, m.log_time_ns, m.topic)
            t = m.log_time_ns
            if isinstance(msg, z.Pose):
                if msg.valid:
                    write(names.topic_pose(msg.car_id), "geometry_msgs/PoseStamped", rm.pose_stamped(msg), t)
                    write(names.TOPIC_TF, "tf2_msgs/TFMessage", rm.tf_message([msg]), t)
            elif isinstance(msg, z.InfoSet):
                write(names.topic_speed(msg.car_id), "geometry_msgs/TwistStamped", rm.twist_stamped(msg), t)
                write(names.topic_info(msg.car_id), "std_msgs/String", rm.json_string(m.data), t)
            elif isinstance(msg, z.QueueSnapshot):
                write(names.topic_queue(msg.zone_id), "std_msgs/String", rm.json_string(m.data), t)
            elif isinstance(msg, z.SafetyEvent):
                write(names.TOPIC_SAFETY, "std_msgs/String", rm.json_string(m.data), t)
            elif isinstance(msg, z.FleetStatus):
                write(names.TOPIC_FLEET_STATUS, "std_msgs/String", rm.json_string(m.data), t)
            if last_cars_ns is None or t - last_cars_ns >= period_ns:
                last_cars_ns = t
                times = [c.pose.t_capture_s for c in state.cars.values() if c.pose is not None]
                write(names.TOPIC_CAR_MARKERS, "visualization_msgs/MarkerArray",
                      rm.car_markers(state, ids, max(times, default=0.0), event_t_s=t / 1e9), t)
        writer.finish()
    return stats


def main(argv: list[str]) -> int:
    """``udssc record export --ros2 run.mcap [-o OUT] [--map NAME]``"""
    p = argparse.ArgumentParser(prog="udssc record export", description="a recording as a ROS 2 bag (MCAP, CDR)")
    p.add_argument("recording", type=Path)
    p.add_argument("--ros2", action="store_true", required=True, help="ROS 2 messages (the only export so far)")
    p.add_argument("-o", "--output", type=Path, help="default: RECORDING with .ros2.mcap")
    p.add_argument("--map", default="merge", help="the run's map (bundled name or .json; default merge)")
    a = p.parse_args(argv)
    out = a.output or default_output(a.recording)
    if out.resolve() == a.recording.resolve():
        print("udssc record export: the output would overwrite the recording", file=sys.stderr)
        return 2
    try:
        import mcap_ros2  # noqa: F401  (named in the error below if missing)

        stats = export_ros2(a.recording, out, city=load_map(a.map))
    except ImportError as exc:
        print(f"udssc record export: needs mcap-ros2-support (pip install 'udssc[ros2]'): {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:  # RecordingError, MapError
        print(f"udssc record export: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {stats.written} ROS 2 messages on {len(stats.topics)} topics to {out} "
          f"(read {stats.read}, skipped {stats.skipped})")
    return 0

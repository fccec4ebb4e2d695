"""ROS 2 message definitions (``ros2msg``) of the types the bridge and the bag use, for the bag's
schemas: a ROS 2 reader (mcap-ros2-support, rosbag2's MCAP plugin) decodes CDR with them.

The texts are the installed packages' ``.msg`` files without comments (the wheels of the ``ros2``
extra; ``tests/ros2/test_ros2_bag.py`` checks they are still equal), kept here so that an export
needs only mcap-ros2-support. ``tf2_msgs/TFMessage`` is the upstream definition, one line.
"""

from __future__ import annotations

import re

PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
                        "uint32", "int64", "uint64", "string", "wstring"})
SEPARATOR = "=" * 80

DEFINITIONS: dict[str, str] = {
    "std_msgs/Header": """\
builtin_interfaces/Time stamp
string frame_id
""",
    "builtin_interfaces/Time": """\
int32 sec
uint32 nanosec
""",
    "builtin_interfaces/Duration": """\
int32 sec
uint32 nanosec
""",
    "std_msgs/String": """\
string data
""",
    "std_msgs/ColorRGBA": """\
float32 r
float32 g
float32 b
float32 a
""",
    "geometry_msgs/PoseStamped": """\
std_msgs/Header header
Pose pose
""",
    "geometry_msgs/Pose": """\
Point position
Quaternion orientation
""",
    "geometry_msgs/Point": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/Quaternion": """\
float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/TransformStamped": """\
std_msgs/Header header
string child_frame_id
Transform transform
""",
    "geometry_msgs/Transform": """\
Vector3 translation
Quaternion rotation
""",
    "geometry_msgs/Vector3": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/TwistStamped": """\
std_msgs/Header header
Twist twist
""",
    "geometry_msgs/Twist": """\
Vector3 linear
Vector3 angular
""",
    "rosgraph_msgs/Clock": """\
builtin_interfaces/Time clock
""",
    "visualization_msgs/MarkerArray": """\
Marker[] markers
""",
    "visualization_msgs/Marker": """\
int32 ARROW=0
int32 CUBE=1
int32 SPHERE=2
int32 CYLINDER=3
int32 LINE_STRIP=4
int32 LINE_LIST=5
int32 CUBE_LIST=6
int32 SPHERE_LIST=7
int32 POINTS=8
int32 TEXT_VIEW_FACING=9
int32 MESH_RESOURCE=10
int32 TRIANGLE_LIST=11
int32 ARROW_STRIP=12
int32 ADD=0
int32 MODIFY=0
int32 DELETE=2
int32 DELETEALL=3
std_msgs/Header header
string ns
int32 id
int32 type
int32 action
geometry_msgs/Pose pose
geometry_msgs/Vector3 scale
std_msgs/ColorRGBA color
builtin_interfaces/Duration lifetime
bool frame_locked
geometry_msgs/Point[] points
std_msgs/ColorRGBA[] colors
string texture_resource
sensor_msgs/CompressedImage texture
UVCoordinate[] uv_coordinates
string text
string mesh_resource
MeshFile mesh_file
bool mesh_use_embedded_materials
""",
    "visualization_msgs/UVCoordinate": """\
float32 u
float32 v
""",
    "visualization_msgs/MeshFile": """\
string filename
uint8[] data
""",
    "sensor_msgs/CompressedImage": """\
std_msgs/Header header
string format
uint8[] data
""",
    "tf2_msgs/TFMessage": """\
geometry_msgs/TransformStamped[] transforms
""",
}


def _dependencies(datatype: str) -> list[str]:
    """The message types a definition's fields name, fully qualified, in order of appearance."""
    pkg = datatype.split("/")[0]
    out: list[str] = []
    for line in DEFINITIONS[datatype].splitlines():
        ftype = re.split(r"[\[<]", line.split()[0], maxsplit=1)[0]
        if ftype in PRIMITIVES:
            continue
        full = "std_msgs/Header" if ftype == "Header" else ftype if "/" in ftype else f"{pkg}/{ftype}"
        if full not in out:
            out.append(full)
    return out


def definition(datatype: str) -> str:
    """The schema text of ``datatype`` (``pkg/Type``) for an MCAP ``ros2msg`` schema: its own
    definition, then every type it depends on (transitively) after a separator line and ``MSG:``."""
    if datatype not in DEFINITIONS:
        raise KeyError(f"no ros2msg definition for {datatype!r} (known: {', '.join(sorted(DEFINITIONS))})")
    seen: list[str] = []
    todo = _dependencies(datatype)
    while todo:
        dep = todo.pop(0)
        if dep in seen or dep == datatype:
            continue
        seen.append(dep)
        todo += _dependencies(dep)
    parts = [DEFINITIONS[datatype].rstrip("\n")]
    parts += [f"{SEPARATOR}\nMSG: {dep}\n{DEFINITIONS[dep].rstrip(chr(10))}" for dep in seen]
    return "\n".join(parts) + "\n"

"""ROS 2 message definitions, as ROS 2 bags store them in MCAP schemas (encoding "ros2msg").

A schema's data is the type's own .msg text followed by every type it depends on, each section introduced by a line of
80 "=" and a "MSG: pkg/Type" line (rosbag2's concatenated format). `MSG_TEXTS` holds the .msg texts of ROS 2 Humble
(comments dropped, fields and defaults unchanged); `msgdef(name)` builds the concatenated text with its dependencies.
Used by the MCAP writer (stages/common/synth/mcap_writer.py) and, for the image prefix, by the reader.
"""
from __future__ import annotations

SEPARATOR = "=" * 80

MSG_TEXTS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\nPose pose\n",
    "geometry_msgs/Wrench": "Vector3  force\nVector3  torque\n",
    "geometry_msgs/WrenchStamped": "std_msgs/Header header\nWrench wrench\n",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
        "uint8[] data\n"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9]  k\nfloat64[9]  r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n"
    ),
}

# The leading fields of sensor_msgs/Image. CDR is sequential, so this type decodes an Image message's header and size
# without touching (or copying) its pixel bytes; the reader uses it for every image after the first.
IMAGE_HEAD_TYPE = "acqlib_msgs/msg/ImageHead"
MSG_TEXTS["acqlib_msgs/ImageHead"] = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"

PRIMITIVES = {
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
    "float32", "float64", "string", "wstring",
}


def short_name(name: str) -> str:
    """"geometry_msgs/msg/Pose" -> "geometry_msgs/Pose" (the form used in MSG: lines and field types)."""
    parts = name.split("/")
    return f"{parts[0]}/{parts[-1]}"


def _dependencies(name: str) -> list[str]:
    """Direct dependencies of a type, in field order (relative names resolve to the type's own package)."""
    pkg = name.split("/")[0]
    out = []
    for line in MSG_TEXTS[name].splitlines():
        if not line.strip():
            continue
        ftype = line.split()[0].split("[")[0].split("<=")[0]
        if ftype in PRIMITIVES:
            continue
        full = ftype if "/" in ftype else f"{pkg}/{ftype}"
        out.append(short_name(full))
    return out


def msgdef(name: str) -> str:
    """Concatenated definition of a type ("pkg/msg/Type" or "pkg/Type") with all its dependencies, depth first."""
    root = short_name(name)
    order: list[str] = []
    todo = [root]
    while todo:
        cur = todo.pop(0)
        if cur in order:
            continue
        order.append(cur)
        todo[:0] = [d for d in _dependencies(cur) if d not in order]
    parts = [MSG_TEXTS[root].rstrip("\n")]
    for dep in order[1:]:
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{MSG_TEXTS[dep].rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


"""ROS 2 message definitions (``ros2msg`` schema text) for the topics hapticguide writes
and the input types ``hapticguide serve`` subscribes to over DDS.

The text follows rosbag2's convention: the top-level definition, then each dependency once
after a ``====`` separator line and ``MSG: pkg/Type``. Tools such as Foxglove and the
``mcap-ros2-support`` decoder need the full dependency closure inside every schema.
"""

from __future__ import annotations

_SEP = "=" * 80

_DEFS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/Wrench": "Vector3 force\nVector3 torque",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\nPose pose",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/PoseWithCovarianceStamped": "std_msgs/Header header\nPoseWithCovariance pose",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\nTwist twist",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "geometry_msgs/Vector3Stamped": "std_msgs/Header header\nVector3 vector",
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist"
    ),
    "geometry_msgs/PointStamped": "std_msgs/Header header\nPoint point",
    "geometry_msgs/WrenchStamped": "std_msgs/Header header\nWrench wrench",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform"
    ),
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    # ROS 2 Humble's Marker (later distributions append texture and mesh-file fields,
    # which readers of this file do not need)
    "visualization_msgs/Marker": (
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n"
        "int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n"
        "int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n"
        "int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n"
        "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n"
        "builtin_interfaces/Duration lifetime\nbool frame_locked\n"
        "geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring text\n"
        "string mesh_resource\nbool mesh_use_embedded_materials"
    ),
    "visualization_msgs/MarkerArray": "Marker[] markers",
}

_DEPS: dict[str, list[str]] = {
    "std_msgs/Header": ["builtin_interfaces/Time"],
    "geometry_msgs/Pose": ["geometry_msgs/Point", "geometry_msgs/Quaternion"],
    "geometry_msgs/Twist": ["geometry_msgs/Vector3"],
    "geometry_msgs/Wrench": ["geometry_msgs/Vector3"],
    "geometry_msgs/PoseStamped": ["std_msgs/Header", "geometry_msgs/Pose"],
    "geometry_msgs/PoseWithCovariance": ["geometry_msgs/Pose"],
    "geometry_msgs/PoseWithCovarianceStamped": ["std_msgs/Header",
                                                "geometry_msgs/PoseWithCovariance"],
    "geometry_msgs/TwistStamped": ["std_msgs/Header", "geometry_msgs/Twist"],
    "geometry_msgs/TwistWithCovariance": ["geometry_msgs/Twist"],
    "geometry_msgs/Vector3Stamped": ["std_msgs/Header", "geometry_msgs/Vector3"],
    "nav_msgs/Odometry": ["std_msgs/Header", "geometry_msgs/PoseWithCovariance",
                          "geometry_msgs/TwistWithCovariance"],
    "sensor_msgs/CompressedImage": ["std_msgs/Header"],
    "geometry_msgs/PointStamped": ["std_msgs/Header", "geometry_msgs/Point"],
    "geometry_msgs/WrenchStamped": ["std_msgs/Header", "geometry_msgs/Wrench"],
    "sensor_msgs/Image": ["std_msgs/Header"],
    "geometry_msgs/Transform": ["geometry_msgs/Vector3", "geometry_msgs/Quaternion"],
    "geometry_msgs/TransformStamped": ["std_msgs/Header", "geometry_msgs/Transform"],
    "nav_msgs/Path": ["std_msgs/Header", "geometry_msgs/PoseStamped"],
    "tf2_msgs/TFMessage": ["geometry_msgs/TransformStamped"],
    "visualization_msgs/Marker": ["std_msgs/Header", "geometry_msgs/Pose",
                                  "geometry_msgs/Vector3", "std_msgs/ColorRGBA",
                                  "builtin_interfaces/Duration", "geometry_msgs/Point"],
    "visualization_msgs/MarkerArray": ["visualization_msgs/Marker"],
}


def _closure(name: str) -> list[str]:
    """Dependencies of ``name`` in first-use order, each once."""
    seen: list[str] = []

    def visit(n: str) -> None:
        for dep in _DEPS.get(n, []):
            if dep not in seen:
                seen.append(dep)
                visit(dep)

    visit(name)
    return seen


def schema_text(ros_type: str) -> str:
    """Full ``ros2msg`` text for ``pkg/msg/Type`` including all nested definitions."""
    short = ros_type.replace("/msg/", "/")
    if short not in _DEFS:
        raise KeyError(f"no message definition for {ros_type!r}; known: {sorted(_DEFS)}")
    parts = [_DEFS[short]]
    parts += [f"{_SEP}\nMSG: {dep}\n{_DEFS[dep]}" for dep in _closure(short)]
    return "\n".join(parts) + "\n"


def stamp(t_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` from integer nanoseconds."""
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}

"""ROS 2 message types as Cyclone DDS sees them, built from their ``ros2msg`` text.

ROS 2 nodes on ``rmw_cyclonedds_cpp`` put topic ``/a/b`` on the DDS topic ``rt/a/b`` with
the type ``pkg::msg::dds_::Type_``: a ``final`` struct in plain (XCDR1) CDR, the bytes
rosbag2 stores in MCAP. hapticguide never builds message objects on this path (samples are
decoded by the ingest's CDR code and encoded by the MCAP writer's encoder), so a type here
only has to describe the wire form: its name and members, from which Cyclone derives the
XTypes type information it announces in discovery. The types are generated from the same
``ros2msg`` text the MCAP files carry (:mod:`hapticguide.data.ros2msgs`, or a recording's
own schema), so there is no second copy of any message definition.
"""

from __future__ import annotations

import re
from typing import Any

from cyclonedds.idl import IdlStruct, make_idl_struct
from cyclonedds.idl import types as idl

_PRIMITIVES: dict[str, Any] = {
    "bool": bool, "byte": idl.byte, "char": idl.uint8, "int8": idl.int8, "uint8": idl.uint8,
    "int16": idl.int16, "uint16": idl.uint16, "int32": idl.int32, "uint32": idl.uint32,
    "int64": idl.int64, "uint64": idl.uint64, "float32": idl.float32, "float64": idl.float64,
    "string": str, "wstring": str,
}
# a field line: type (with optional array suffix) then name; constants have "=" in the name
_CONSTANT = re.compile(r"^\S+\s+\w+\s*=")
_FIELD = re.compile(r"^(?P<type>[\w/]+)(?:<=\d+)?(?P<array>\[(?P<bound><=)?(?P<n>\d*)\])?\s+"
                    r"(?P<name>\w+)(?:\s|$)")


class MessageTypeError(ValueError):
    """A ``ros2msg`` definition this module cannot turn into a DDS type."""


def dds_topic(topic: str) -> str:
    """The DDS topic of a ROS 2 topic (``/cmd_vel`` -> ``rt/cmd_vel``)."""
    return "rt/" + topic.lstrip("/")


def dds_type_name(ros_type: str) -> str:
    """``geometry_msgs/msg/Twist`` or ``geometry_msgs/Twist`` ->
    ``geometry_msgs::msg::dds_::Twist_``."""
    pkg, name = _split(ros_type)
    return f"{pkg}::msg::dds_::{name}_"


def ros_type_name(dds_name: str) -> str:
    """The inverse of :func:`dds_type_name`; other names (not ROS 2's) come back unchanged."""
    m = re.fullmatch(r"(\w+)::msg::dds_::(\w+)_", dds_name)
    return f"{m[1]}/msg/{m[2]}" if m else dds_name


def _split(ros_type: str) -> tuple[str, str]:
    parts = ros_type.split("/")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[1] != "msg"):
        raise MessageTypeError(f"{ros_type!r} is not a ROS 2 message type (pkg/msg/Type)")
    return parts[0], parts[-1]


def _definitions(ros_type: str, text: str) -> dict[str, list[str]]:
    """``pkg/Type`` -> field lines, from rosbag2's concatenated schema text."""
    pkg, name = _split(ros_type)
    defs: dict[str, list[str]] = {}
    current = f"{pkg}/{name}"
    defs[current] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if set(line) == {"="}:
            current = ""
        elif line.startswith("MSG:"):
            p, n = _split(line[4:].strip())
            current = f"{p}/{n}"
            defs[current] = []
        elif current:
            defs[current].append(line)
    return defs


def idl_type(ros_type: str, text: str) -> type[IdlStruct]:
    """The Cyclone DDS type of ``ros_type`` (``pkg/msg/Type``) whose ``ros2msg`` schema,
    dependencies included, is ``text``."""
    defs = _definitions(ros_type, text)
    built: dict[str, type[IdlStruct]] = {}

    def member(field_type: str, pkg: str) -> Any:
        if field_type in _PRIMITIVES:
            return _PRIMITIVES[field_type]
        if "/" not in field_type:
            field_type = "std_msgs/Header" if field_type == "Header" else f"{pkg}/{field_type}"
        return struct(field_type)

    def struct(key: str) -> type[IdlStruct]:
        if key not in built:
            if key not in defs:
                raise MessageTypeError(f"the schema of {ros_type} lacks the definition of "
                                       f"{key}")
            pkg = key.split("/")[0]
            fields: dict[str, Any] = {}
            for line in defs[key]:
                if _CONSTANT.match(line):
                    continue  # a constant, not a member
                m = _FIELD.match(line)
                if m is None:
                    raise MessageTypeError(f"{ros_type}: cannot read the line {line!r} of "
                                           f"{key}")
                t = member(m["type"], pkg)
                if m["array"] and m["n"] and not m["bound"]:
                    t = idl.array[t, int(m["n"])]
                elif m["array"]:
                    t = idl.sequence[t, int(m["n"])] if m["n"] else idl.sequence[t]
                fields[m["name"]] = t
            if not fields:  # an empty ROS 2 message carries one uint8 on the wire
                fields["structure_needs_at_least_one_member"] = idl.uint8
            built[key] = make_idl_struct(key.replace("/", "_"), dds_type_name(key), fields)
        return built[key]

    return struct(next(iter(defs)))

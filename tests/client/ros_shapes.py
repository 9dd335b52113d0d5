"""ROS 2 message shapes without ROS: the ``rosbags`` type store of each distribution, plus the
``NavigateThroughPoses`` goal of Nav2 (``nav2_msgs`` is not in the store: its goal is added from its
definition: ``PoseStamped[]`` up to Jazzy, ``nav_msgs/Goals`` from Kilted)."""

from __future__ import annotations

from functools import cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Nodetype

STORES = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED}
NTP_GOAL = "nav2_msgs/action/NavigateThroughPoses_Goal"
NTP_GOAL_DEF = {"humble": "geometry_msgs/PoseStamped[] poses\nstring behavior_tree",
                "jazzy": "geometry_msgs/PoseStamped[] poses\nstring behavior_tree",
                "kilted": "nav_msgs/Goals poses\nstring behavior_tree"}


@cache
def store(distro: str):
    ts = get_typestore(STORES[distro])
    ts.register(get_types_from_msg(NTP_GOAL_DEF[distro], NTP_GOAL))
    return ts


def build(ts, typename: str, data):
    """The message of ``typename`` from rosbridge-style ``data``: every field given, no other key."""
    _, fields = ts.fielddefs[typename]
    names = [n for n, _ in fields]
    if set(data) != set(names):
        raise KeyError(f"{typename}: fields {sorted(names)}, got {sorted(data)}")
    kw = {}
    for name, (kind, detail) in fields:
        v = data[name]
        if kind == Nodetype.NAME:
            kw[name] = build(ts, detail, v)
        elif kind in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            (ikind, idetail), _ = detail
            if ikind != Nodetype.NAME:
                raise TypeError(f"{typename}.{name}: only message sequences are used here")
            kw[name] = [build(ts, idetail, x) for x in v]
        else:
            kw[name] = v
    return ts.types[typename](**kw)


def roundtrip(distro: str, typename: str, data):
    """``data`` as a message of ``distro``, serialised to CDR and read back."""
    ts = store(distro)
    return ts.deserialize_cdr(ts.serialize_cdr(build(ts, typename, data), typename), typename)

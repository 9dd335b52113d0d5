"""Stand-ins for the rclpy side (rclpy, its message classes, tf2_ros), enough to construct and
wire lamp_nav2.node without ROS: messages with ``__slots__`` and default-constructed nested
messages, a Node that records what it creates, futures the test resolves by hand."""

from __future__ import annotations

import copy
import sys
import types


class Msg:
    __slots__: tuple[str, ...] = ()
    _fields: dict = {}

    def __init__(self, **kw):
        for f, t in self._fields.items():
            setattr(self, f, t() if isinstance(t, type) and issubclass(t, Msg) else copy.copy(t))
        for k, v in kw.items():
            setattr(self, k, v)


def msg(name: str, **fields) -> type:
    return type(name, (Msg,), {"__slots__": tuple(fields), "_fields": fields})


Time = msg("Time", sec=0, nanosec=0)
Header = msg("Header", stamp=Time, frame_id="")
Point = msg("Point", x=0.0, y=0.0, z=0.0)
Quaternion = msg("Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)
Pose = msg("Pose", position=Point, orientation=Quaternion)
PoseStamped = msg("PoseStamped", header=Header, pose=Pose)
Goals = msg("Goals", header=Header, goals=[])
String = msg("String", data="")


class Future:
    def __init__(self):
        self.callbacks, self._result = [], None

    def add_done_callback(self, cb):
        self.callbacks.append(cb)

    def set_result(self, value):
        self._result = value
        for cb in self.callbacks:
            cb(self)

    def result(self):
        return self._result


class Recorder:
    def __init__(self, *args, **kw):
        self.args, self.kw, self.calls = args, kw, []


class Publisher(Recorder):
    def publish(self, m):
        self.calls.append(m)


class ServiceClient(Recorder):
    ready = True

    def service_is_ready(self):
        return self.ready

    def call_async(self, req):
        f = Future()
        self.calls.append((req, f))
        return f


class ActionClient(Recorder):
    ready = True

    def server_is_ready(self):
        return self.ready

    def send_goal_async(self, goal, feedback_callback=None):
        f = Future()
        self.calls.append((goal, feedback_callback, f))
        return f


class GoalHandle:
    def __init__(self, accepted):
        self.accepted, self.canceled, self.result_future = accepted, 0, Future()

    def get_result_async(self):
        return self.result_future

    def cancel_goal_async(self):
        self.canceled += 1
        return Future()


class Node:
    overrides: dict = {}
    """Parameter values as a launch file would give them."""

    def __init__(self, name, **kw):
        self.name, self.param_values, self.subs, self.pubs, self.services, self.clients, self.timers = \
            name, {}, {}, {}, {}, {}, []
        self.guards, self.logged, self.clock = [], [], (7, 9)

    def declare_parameter(self, name, default):
        self.param_values.setdefault(name, self.overrides.get(name, default))

    def get_parameter(self, name):
        return types.SimpleNamespace(value=self.param_values[name])

    def create_guard_condition(self, cb):
        g = types.SimpleNamespace(cb=cb, triggered=0)
        g.trigger = lambda: setattr(g, "triggered", g.triggered + 1)
        self.guards.append(g)
        return g

    def create_publisher(self, typ, topic, qos):
        self.pubs[topic] = Publisher(typ, topic, qos)
        return self.pubs[topic]

    def create_subscription(self, typ, topic, cb, qos):
        self.subs[topic] = cb

    def create_service(self, typ, name, cb):
        self.services[name] = cb

    def create_client(self, typ, name):
        self.clients[name] = ServiceClient(typ, name)
        return self.clients[name]

    def create_timer(self, period, cb):
        self.timers.append((period, cb))

    def get_clock(self):
        now = types.SimpleNamespace(seconds_nanoseconds=lambda: self.clock)
        return types.SimpleNamespace(now=lambda: now)

    def get_logger(self):
        log = lambda level: (lambda m: self.logged.append((level, m)))  # noqa: E731
        return types.SimpleNamespace(info=log("info"), warning=log("warn"), error=log("error"))

    def destroy_node(self):
        pass


class Buffer:
    transform = None

    def lookup_transform(self, target, source, when):
        if self.transform is None:
            raise LookupError(f"no transform {target} -> {source}")
        return self.transform


def install(monkeypatch, *, kilted: bool) -> types.SimpleNamespace:
    """Put the stand-ins in ``sys.modules``; returns them by name."""
    goal_poses = Goals if kilted else list
    ntp_goal = msg("NavigateThroughPoses_Goal", poses=goal_poses, behavior_tree="")
    trigger = types.SimpleNamespace(Request=msg("TriggerRequest"),
                                    Response=msg("TriggerResponse", success=False, message=""))
    mods = {
        "rclpy": types.SimpleNamespace(init=lambda args=None: None, spin=lambda n: None, try_shutdown=lambda: None),
        "rclpy.node": types.SimpleNamespace(Node=Node),
        "rclpy.action": types.SimpleNamespace(ActionClient=ActionClient),
        "rclpy.qos": types.SimpleNamespace(QoSProfile=Recorder,
                                           DurabilityPolicy=types.SimpleNamespace(TRANSIENT_LOCAL="transient_local")),
        "rclpy.time": types.SimpleNamespace(Time=lambda: 0),
        "action_msgs.msg": types.SimpleNamespace(GoalStatus=types.SimpleNamespace(
            STATUS_SUCCEEDED=4, STATUS_CANCELED=5, STATUS_ABORTED=6)),
        "geometry_msgs.msg": types.SimpleNamespace(PoseStamped=PoseStamped),
        "nav2_msgs.action": types.SimpleNamespace(NavigateThroughPoses=types.SimpleNamespace(Goal=ntp_goal)),
        "std_msgs.msg": types.SimpleNamespace(String=String),
        "std_srvs.srv": types.SimpleNamespace(Trigger=trigger),
        "tf2_ros": types.SimpleNamespace(Buffer=Buffer, TransformListener=Recorder),
    }
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.delitem(sys.modules, "lamp_nav2.node", raising=False)
    return types.SimpleNamespace(**{k.replace(".", "_"): v for k, v in mods.items()}, Trigger=trigger)

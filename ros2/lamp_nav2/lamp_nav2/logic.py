"""What the node decides, in plain Python (no rclpy): which leg to drive, what to send Nav2, what
to do on a failure, on ``found: false``, at a lift or stairs, on a new goal.

:class:`Navigator` is a state machine driven by events (a text goal, the answer, Nav2's goal
response, feedback and result, the transition hook's reply, the operator, a cancel, a clock tick)
and acting through :class:`Ports`, which the rclpy node implements (``lamp_nav2.node``) and the
tests fake. Every event arrives on the executor's thread; the one slow call, the HTTP query, runs
through ``Ports.run_background`` off that thread and its outcome comes back as an event.

States: ``idle`` -> ``querying`` -> (``confirming``: found false, the operator is asked) ->
``driving`` leg i -> (``transition`` after leg i: the lift/stairs hook) -> ``driving`` leg i+1 ...
-> ``succeeded``; or ``failed`` / ``canceled`` from any active state. A new goal cancels the one
in progress (its Nav2 goal too) and starts over; late events of an old goal are ignored.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from lamp_client import Answer, LampApiError, NavLeg, goal_poses, to_nav2_legs

from .params import Params

ACTIVE = ("querying", "confirming", "driving", "transition")


class Ports(Protocol):
    """What the logic needs of the ROS side (see ``lamp_nav2.node.LampNav2Node``)."""

    def now(self) -> dict[str, int]:
        """The node clock (``use_sim_time`` aware) as ``{sec, nanosec}``."""

    def monotonic(self) -> float:
        """Seconds for timeouts."""

    def robot_start(self) -> dict[str, Any]:
        """The robot's pose in the map frame as a PoseStamped dict (TF); raises when unknown."""

    def run_background(self, fn: Callable[[], Any], done: Callable[[Any, BaseException | None], None]) -> None:
        """Run ``fn`` off the executor thread; call ``done(result, error)`` back on it."""

    def send_goal(self, token: tuple[int, int], poses: Any) -> None:
        """Send ``NavigateThroughPoses`` with ``Goal.poses = poses``; report with ``on_goal_response``,
        ``on_feedback`` and ``on_result`` under ``token``."""

    def cancel_goal(self, token: tuple[int, int]) -> None:
        """Cancel the Nav2 goal sent under ``token`` (if it was accepted)."""

    def call_transition(self, token: tuple[int, int], transition: dict[str, Any]) -> None:
        """Call the lift/stairs hook; report with ``on_transition_done(token, ok, message)``."""

    def ask_operator(self, request: dict[str, Any]) -> None:
        """Publish a question for an operator (answered with ``on_operator``)."""

    def publish_state(self, state: dict[str, Any]) -> None: ...

    def log(self, level: str, message: str) -> None: ...


QueryFn = Callable[[str, dict[str, Any]], Answer]
"""``query(text, start) -> Answer`` (blocking; raises LampApiError or an httpx error)."""


@dataclass
class Navigator:
    params: Params
    ports: Ports
    query: QueryFn
    distro: str = "humble"
    """Goal shape of NavigateThroughPoses (``lamp_client.GOAL_SHAPES``)."""
    level: str | None = None
    state: str = "idle"
    text: str = ""
    message: str = ""
    legs: list[NavLeg] = field(default_factory=list)
    leg: int = -1
    gen: int = 0
    answer: Answer | None = None
    feedback: dict[str, Any] = field(default_factory=dict)
    deadline: float | None = None
    _goal_out: tuple[int, int] | None = None

    def __post_init__(self):
        self.level = self.level or self.params.level_name or None

    # ------------------------------------------------------------------ events
    def on_goal(self, text: str) -> None:
        """A new text goal: cancels the goal in progress, then asks LAMP (off the executor thread)."""
        text = text.strip()
        if not text:
            self.ports.log("warn", "empty goal ignored")
            return
        self._stop("replaced by a new goal")
        self.gen += 1
        gen, self.text, self.legs, self.leg, self.answer, self.feedback = self.gen, text, [], -1, None, {}
        try:
            start = self.ports.robot_start()
        except Exception as e:  # noqa: BLE001 - no TF yet
            return self._fail(f"no robot pose in {self.params.map_frame}: {e}")
        if self.level:
            start = {**start, "level_name": self.level}
        self._set("querying", f"asking LAMP for '{text}'")
        self.ports.run_background(lambda: self.query(text, start), lambda res, err: self._on_answer(gen, res, err))

    def on_level(self, level: str) -> None:
        self.level = level.strip() or None

    def on_cancel(self) -> bool:
        """Cancel what is in progress; False when there was nothing to cancel."""
        if self.state not in ACTIVE:
            return False
        self._stop("canceled")
        self.gen += 1
        self._set("canceled", "canceled")
        return True

    def on_goal_response(self, token: tuple[int, int], accepted: bool) -> bool:
        """Nav2 accepted or rejected a leg's goal. Returns whether the goal is still wanted: False for
        a goal accepted after a new goal or a cancel replaced it (the edge then cancels it)."""
        if self._stale(token, "driving"):
            return False
        if not accepted:
            self._goal_out = None
            self._fail(f"Nav2 rejected leg {token[1] + 1} ({self.legs[token[1]].level_name})")
        return accepted

    def on_feedback(self, token: tuple[int, int], feedback: dict[str, Any]) -> None:
        if not self._stale(token, "driving"):
            self.feedback = dict(feedback)

    def on_result(self, token: tuple[int, int], status: str, error: str = "") -> None:
        """Nav2's result of a leg: ``status`` is ``succeeded``, ``aborted`` or ``canceled``."""
        if self._stale(token, "driving"):
            return
        self._goal_out = None
        lg = self.legs[token[1]]
        if status != "succeeded":
            return self._fail(f"Nav2 {status} leg {lg.index + 1}/{lg.count} on {lg.level_name}"
                              + (f": {error}" if error else ""))
        if lg.transition is None:
            return self._set("succeeded", f"reached '{self.text}' on {lg.level_name}")
        t = lg.transition.model_dump(mode="json")
        self._set("transition", f"{t['type']} {t['id']}: {t['from_level']} -> {t['to_level']}")
        self.deadline = self.ports.monotonic() + self.params.transition_timeout_s
        if self.params.transition_service:
            self.ports.call_transition(token, t)
        else:
            self.ports.ask_operator({"kind": "transition", "goal": self.text, "transition": t,
                                     "reply": "'done' when the robot is on the next level, 'abort' to stop"})

    def on_transition_done(self, token: tuple[int, int], ok: bool, message: str = "") -> None:
        if self._stale(token, "transition"):
            return
        if not ok:
            return self._fail(f"transition failed: {message or 'the hook said no'}")
        self.level = self.legs[token[1]].transition.to_level
        self._drive(token[1] + 1)

    def on_operator(self, reply: str) -> None:
        """An operator's reply: ``go``/``done``/``continue`` or ``abort``."""
        word = reply.strip().lower()
        if self.state not in ("confirming", "transition") or (self.state == "transition"
                                                               and self.params.transition_service):
            self.ports.log("info", f"operator reply '{reply}' ignored in state {self.state}")
            return
        if word == "abort":
            return self._fail("the operator aborted")
        if word not in ("go", "done", "continue", "yes"):
            self.ports.log("warn", f"operator reply '{reply}' not understood (go, done, continue, abort)")
            return
        if self.state == "confirming":
            self._drive(0)
        else:
            self.on_transition_done((self.gen, self.leg), True, "operator")

    def tick(self) -> None:
        """Timeouts (a timer calls this): a transition or an operator answer that takes too long."""
        if self.deadline is not None and self.state in ("confirming", "transition") \
                and self.ports.monotonic() > self.deadline:
            self._fail(f"no answer within {self.params.transition_timeout_s:g} s in state {self.state}")

    # ------------------------------------------------------------------ internals
    def _on_answer(self, gen: int, answer: Answer | None, err: BaseException | None) -> None:
        if gen != self.gen or self.state != "querying":
            return  # a newer goal or a cancel came first
        if err is not None:
            if isinstance(err, LampApiError):
                return self._fail(f"LAMP refused '{self.text}': {err.code}: {err.detail}")
            return self._fail(f"no answer for '{self.text}': {type(err).__name__}: {err}")
        self.answer = answer
        try:
            self.legs = list(to_nav2_legs(answer))
        except ValueError as e:
            return self._fail(f"the answer cannot be driven: {e}")
        if self.level and self.legs[0].level_name != self.level:
            return self._fail(f"the route starts on {self.legs[0].level_name}, the robot is on {self.level}")
        if answer.found:
            return self._drive(0)
        why = f"'{self.text}' is probably not on this map (confidence {answer.confidence})"
        if self.params.on_not_found == "abort":
            return self._fail(why)
        self._set("confirming", why)
        self.deadline = self.ports.monotonic() + self.params.transition_timeout_s
        self.ports.ask_operator({"kind": "not_found", "goal": self.text, "confidence": answer.confidence,
                                 "goal_level": answer.level_name, "reply": "'go' to drive anyway, 'abort' to stop"})

    def _drive(self, i: int) -> None:
        self.leg, self.deadline, self.feedback = i, None, {}
        lg = self.legs[i]
        stamp = self.ports.now()
        poses = [{**p, "header": {**p["header"], "stamp": dict(stamp)}} for p in lg.poses]
        self._set("driving", f"leg {i + 1}/{lg.count} on {lg.level_name}: {len(poses)} via-points")
        self._goal_out = (self.gen, i)
        self.ports.send_goal(self._goal_out, goal_poses(poses, self.distro))

    def _stop(self, why: str) -> None:
        if self._goal_out is not None:
            self.ports.cancel_goal(self._goal_out)
            self.ports.log("info", f"Nav2 goal of leg {self._goal_out[1] + 1} canceled: {why}")
            self._goal_out = None

    def _stale(self, token: tuple[int, int], state: str) -> bool:
        return token != (self.gen, self.leg) or self.state != state

    def _fail(self, message: str) -> None:
        self._stop(message)
        self._set("failed", message, level="error")

    def _set(self, state: str, message: str, level: str = "info") -> None:
        self.state, self.message = state, message
        if state not in ("driving", "transition", "confirming"):
            self.deadline = None
        self.ports.log(level, message)
        self.ports.publish_state(self.snapshot())

    def snapshot(self) -> dict[str, Any]:
        """The state as published on ``~/state`` (JSON in a std_msgs/String)."""
        lg = self.legs[self.leg] if 0 <= self.leg < len(self.legs) else None
        return {"state": self.state, "goal": self.text, "message": self.message, "level": self.level,
                "leg": self.leg + 1 if lg else None, "legs": len(self.legs) or None,
                "leg_level": lg.level_name if lg else None,
                "query_id": self.answer.query_id if self.answer else None,
                "found": self.answer.found if self.answer else None, "feedback": self.feedback or None,
                "stamp": self.ports.now()}


def state_json(state: dict[str, Any]) -> str:
    return json.dumps(state, separators=(",", ":"))


def make_query(client, params: Params) -> QueryFn:
    """``query(text, start)`` through a ``lamp_client.LampClient`` with the node's parameters."""
    def query(text: str, start: dict[str, Any]) -> Answer:
        return client.query(params.site_id, text=text, start=start, options=params.query_options() or None,
                            client_id=params.client_id or None)
    return query

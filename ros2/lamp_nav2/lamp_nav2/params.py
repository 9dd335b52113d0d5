"""The node's parameters: names, defaults (config/params.yaml holds the same) and their checks.

Plain Python: the rclpy node declares each of :data:`DEFAULTS` and builds :class:`Params` from them.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

DEFAULTS: dict[str, object] = {
    "lamp_url": "http://127.0.0.1:8000",   # the LAMP service
    "site_id": "sim-small",
    "api_key": "",                         # read key, if the deployment sets one (Authorization: Bearer)
    "client_id": "",                       # shown in the operators' live view
    "level_name": "",                      # the robot's level at start (needed on multi-level sites) ...
    "level_topic": "",                     # ... or a std_msgs/String topic that says it
    "map_frame": "map",
    "base_frame": "base_link",             # the start is TF map_frame -> base_frame
    "via_spacing_m": 2.0,                  # options.nav_path_spacing_m (0: the service's default)
    "allow_stairs": False,                 # options.allow_stairs: may routes climb stairs?
    "query_timeout_s": 10.0,               # one HTTP request
    "retry_total_s": 30.0,                 # all retries of one query (connect errors, 502/503/504)
    "on_not_found": "abort",               # found: false -> "abort", or "ask" the operator
    "transition_service": "",              # std_srvs/Trigger called at each lift/stairs; "": ask the operator
    "transition_timeout_s": 600.0,         # the most a transition (lift ride) or an operator answer may take
    "nav_action": "navigate_through_poses",
    "ros_distro": "auto",                  # goal shape: auto (from the message), humble, jazzy, kilted
}

NOT_FOUND_POLICIES = ("abort", "ask")


def _as(default: object, value: object) -> object:
    if isinstance(default, bool) and isinstance(value, str):
        return value.strip().lower() in ("1", "true", "yes")
    return type(default)(value)


@dataclass(frozen=True)
class Params:
    lamp_url: str
    site_id: str
    api_key: str
    client_id: str
    level_name: str
    level_topic: str
    map_frame: str
    base_frame: str
    via_spacing_m: float
    allow_stairs: bool
    query_timeout_s: float
    retry_total_s: float
    on_not_found: str
    transition_service: str
    transition_timeout_s: float
    nav_action: str
    ros_distro: str

    def __post_init__(self):
        if self.on_not_found not in NOT_FOUND_POLICIES:
            raise ValueError(f"on_not_found must be one of {NOT_FOUND_POLICIES}, not {self.on_not_found!r}")
        for f in ("query_timeout_s", "retry_total_s", "transition_timeout_s"):
            if getattr(self, f) <= 0:
                raise ValueError(f"{f} must be > 0")
        if self.via_spacing_m < 0:
            raise ValueError("via_spacing_m must be >= 0")
        if not self.site_id or not self.lamp_url:
            raise ValueError("lamp_url and site_id must be set")

    @classmethod
    def from_values(cls, values: dict[str, object] | None = None) -> "Params":
        """DEFAULTS overridden by ``values`` (unknown names raise KeyError)."""
        values = dict(values or {})
        unknown = set(values) - set(DEFAULTS)
        if unknown:
            raise KeyError(f"unknown parameters: {sorted(unknown)}")
        merged = {**DEFAULTS, **values}
        return cls(**{f.name: _as(DEFAULTS[f.name], merged[f.name]) for f in fields(cls)})

    def query_options(self) -> dict[str, object]:
        opts: dict[str, object] = {}
        if self.via_spacing_m > 0:
            opts["nav_path_spacing_m"] = self.via_spacing_m
        if self.allow_stairs:
            opts["allow_stairs"] = True
        return opts

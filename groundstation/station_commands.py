"""What the API's requests do to the pipelines: the command handler behind ``StationApi``.

Shared by the real-time loop (groundstation/realtime_service.py) and any lockstep caller (tests,
``bench faults``): a request is a dict, the reply a dict, a refusal an :class:`ApiError` whose
message names the field and what was expected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any


class ApiError(ValueError):
    """A request that cannot be carried out; the message goes back to the client."""


COMMANDS = (
    "status",
    "takeoff",
    "land",
    "hold",
    "emergency_stop",
    "goto",
    "set_trajectory",
    "add_obstacle",
    "remove_obstacle",
)


def _vec3(request: dict, key: str) -> tuple[float, float, float]:
    v = request.get(key)
    if (
        not isinstance(v, list)
        or len(v) != 3
        or not all(
            isinstance(x, int | float)
            and not isinstance(x, bool)
            and math.isfinite(float(x))
            and abs(float(x)) < 1e6
            for x in v
        )
    ):
        raise ApiError(f"{key} must be three finite numbers [x, y, z], got {str(v)[:80]}")
    return (float(v[0]), float(v[1]), float(v[2]))


class StationCommands:
    """What the API's requests do to the pipelines (shared by the real-time and lockstep loops)."""

    def __init__(self, pipelines: Sequence, config) -> None:
        self.pipelines = list(pipelines)
        self.config = config
        self.by_name = {p.name: p for p in self.pipelines}
        self.obstacles: dict[str, Any] = {f"config{k}": e for k, e in enumerate(config.obstacles)}

    def _targets(self, request: dict, required: bool = False) -> list:
        name = request.get("drone")
        if name is None:
            if required:
                raise ApiError("drone is required for this command")
            return self.pipelines
        if not isinstance(name, str) or name not in self.by_name:
            raise ApiError(f"unknown drone {str(name)[:40]!r}; drones: {', '.join(self.by_name)}")
        return [self.by_name[name]]

    def __call__(self, request: dict) -> dict:
        cmd = request.get("cmd")
        if cmd not in COMMANDS:
            raise ApiError(f"unknown cmd {str(cmd)[:40]!r}; expected one of {', '.join(COMMANDS)}")
        if cmd == "status":
            return {
                "drones": {p.name: self.status(p) for p in self._targets(request)},
                "obstacles": sorted(self.obstacles),
            }
        if cmd in ("takeoff", "land", "hold", "emergency_stop"):
            targets = self._targets(request)
            for p in targets:
                p.request(cmd)
            return {"queued": [p.name for p in targets]}
        if cmd == "goto":
            target = _vec3(request, "position")
            speed = request.get("speed_mps", 0.5)
            if isinstance(speed, bool) or not isinstance(speed, int | float) or not 0.05 <= speed <= 2.0:
                raise ApiError(f"speed_mps must be a number in 0.05..2 m/s, got {str(speed)[:40]}")
            self._inside(target, "position")
            (p,) = self._targets(request, required=True)
            try:
                p.goto(target, float(speed))
            except ValueError as exc:
                raise ApiError(str(exc)) from None
            return {"drone": p.name, "position": list(target)}
        if cmd == "set_trajectory":
            from groundstation.config import ConfigError, parse_trajectory

            (p,) = self._targets(request, required=True)
            try:
                traj = parse_trajectory(request.get("trajectory"))
            except ConfigError as exc:
                raise ApiError(str(exc).removeprefix("request: ")) from None
            try:
                p.set_trajectory(traj)
            except ValueError as exc:
                raise ApiError(str(exc)) from None
            return {"drone": p.name, "kind": traj.kind}
        if cmd == "add_obstacle":
            from planning.obstacles import Ellipsoid

            name = request.get("name")
            if not isinstance(name, str) or not 0 < len(name) <= 40:
                raise ApiError("name must be a string of 1..40 characters")
            try:
                e = Ellipsoid(_vec3(request, "centre"), _vec3(request, "half_axes"))
            except ValueError as exc:
                raise ApiError(str(exc)) from None
            if len(self.obstacles) >= 4 and name not in self.obstacles:
                raise ApiError("at most 4 obstacles (the planner's ellipsoid slots)")
            self.obstacles[name] = e
            self._push_obstacles()
            return {"obstacles": sorted(self.obstacles)}
        name = request.get("name")
        if name not in self.obstacles:
            raise ApiError(
                f"no obstacle named {str(name)[:40]!r}; obstacles: {', '.join(sorted(self.obstacles))}"
            )
        del self.obstacles[name]
        self._push_obstacles()
        return {"obstacles": sorted(self.obstacles)}

    def _inside(self, p: tuple[float, float, float], key: str) -> None:
        lo, hi = self.config.safety.geofence_lower, self.config.safety.geofence_upper
        if not all(lo[k] + 0.1 <= p[k] <= hi[k] - 0.1 for k in range(3)):
            raise ApiError(f"{key} {list(p)} is outside the geofence (0.1 m inside {list(lo)}..{list(hi)})")

    def _push_obstacles(self) -> None:
        obstacles = tuple(self.obstacles.values())
        for p in self.pipelines:
            p.set_obstacles(obstacles)

    @staticmethod
    def status(p) -> dict:
        return drone_status(p)


def drone_status(p) -> dict:
    """One pipeline's state as the API reports it (status replies and ``state.<drone>``)."""
    return {
        "state": p.state.value,
        "position": list(p.pose.position) if p.pose else None,
        "battery_v": p.telemetry.battery_v if p.telemetry else None,
        "link_up": p.link_up,
        "failsafes": list(p.fsm.failsafes),
    }

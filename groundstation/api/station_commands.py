"""What the API's requests do to the pipelines: the command handler behind ``StationApi``.

Shared by the real-time loop (groundstation/station/realtime_service.py) and any lockstep caller (tests,
``bench faults``): a request is a dict, the reply a dict, a refusal an :class:`ApiError` whose
message names the field and what was expected. What a request asks of a drone reaches its
pipeline as a typed message (groundstation/core/pipeline_inputs.py) through the fleet shell's one
entry (groundstation/station/fleet.py ``FleetShell.submit``), recorded like every input.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from groundstation.core.pipeline_inputs import GotoRequest, ObstacleUpdate, OperatorRequest, TrajectoryRequest

if TYPE_CHECKING:
    from groundstation.station.fleet import FleetShell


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


FLIGHT_COMMANDS = ("takeoff", "land", "hold", "emergency_stop")


class StationCommands:
    """What the API's requests do to the pipelines (shared by the real-time and lockstep loops).

    A request that changes a flight passes the checks a configuration passes
    (planning/reference/flight_envelope.py): a ``goto`` or ``set_trajectory`` is refused unless its whole
    reference (from where the drone's reference is now) stays inside the geofence with the drone's
    size to spare, above the floor, within the planner's speed and the drone's tilt, with its goal
    outside every obstacle; an ``add_obstacle`` unless the new set fits inside the fence, does not
    overlap, and touches no drone nor any place a drone is bound for. A flight command (take-off,
    land, hold, emergency stop) is refused with the reason when it would not apply in the drone's
    state; to every drone (no ``drone``) it is queued where it applies and the reply names the
    drones it does not apply to (refused when it applies to none)."""

    def __init__(self, fleet: FleetShell) -> None:
        from groundstation.planning.reference.flight_envelope import FlightEnvelope

        self.fleet = fleet
        self.pipelines = list(fleet.pipelines)
        self.config = config = fleet.config
        self.envelope = FlightEnvelope.of(config)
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
        if cmd in FLIGHT_COMMANDS:
            return self._flight_command(cmd, request)
        if cmd == "goto":
            return self._goto(request)
        if cmd == "set_trajectory":
            return self._set_trajectory(request)
        if cmd == "add_obstacle":
            return self._add_obstacle(request)
        name = request.get("name")
        if name not in self.obstacles:
            raise ApiError(
                f"no obstacle named {str(name)[:40]!r}; obstacles: {', '.join(sorted(self.obstacles))}"
            )
        del self.obstacles[name]
        self._push_obstacles()
        return {"obstacles": sorted(self.obstacles)}

    # ----------------------------------------------------------------------------- flight commands
    def _flight_command(self, cmd: str, request: dict) -> dict:
        targets = self._targets(request)
        refused = {p.name: why for p in targets if (why := p.fsm.refusal(cmd)) is not None}
        if len(targets) == 1 and refused:
            (p,) = targets
            raise ApiError(f"{cmd} refused: {p.name} {refused[p.name]}")
        queued = [p for p in targets if p.name not in refused]
        if not queued:
            raise ApiError(f"{cmd} refused: it applies to no drone (" +
                           "; ".join(f"{n} {why}" for n, why in refused.items()) + ")")
        for p in queued:
            self.fleet.submit(self.fleet.index(p.name), OperatorRequest(cmd))
        result: dict[str, Any] = {"queued": [p.name for p in queued]}
        if refused:
            result["not_applied"] = refused
        if cmd == "hold":
            result["lands_after_s"] = self.config.safety.hold_s
        return result

    # ----------------------------------------------------------------------------- references
    def _goto(self, request: dict) -> dict:
        from groundstation.planning.reference.flight_envelope import goal_problems

        target = _vec3(request, "position")
        speed = request.get("speed_mps", 0.5)
        if isinstance(speed, bool) or not isinstance(speed, int | float) or not 0.05 <= speed <= 2.0:
            raise ApiError(f"speed_mps must be a number in 0.05..2 m/s, got {str(speed)[:40]}")
        if speed > self.envelope.max_speed_mps:
            raise ApiError(f"speed_mps {speed:g} m/s is faster than the planner's velocity bound "
                           f"planner.max_speed_mps = {self.envelope.max_speed_mps:g} m/s")
        self._inside(target, "position")
        problems = goal_problems(self.envelope, target, self._obstacle_tuple(), "position")
        if problems:
            raise ApiError("goto refused: " + "; ".join(problems))
        (p,) = self._targets(request, required=True)
        self._check_reference(p, "goto", (target, float(speed)))
        try:
            self.fleet.submit(self.fleet.index(p.name), GotoRequest(target, float(speed)))
        except ValueError as exc:
            raise ApiError(str(exc)) from None
        return {"drone": p.name, "position": list(target)}

    def _set_trajectory(self, request: dict) -> dict:
        from groundstation.config.station_config import ConfigError, parse_trajectory

        (p,) = self._targets(request, required=True)
        try:
            traj = parse_trajectory(request.get("trajectory"))
        except ConfigError as exc:
            raise ApiError(str(exc).removeprefix("request: ")) from None
        self._check_reference(p, "set_trajectory", traj)
        try:
            self.fleet.submit(self.fleet.index(p.name), TrajectoryRequest(traj))
        except ValueError as exc:
            raise ApiError(str(exc)) from None
        return {"drone": p.name, "kind": traj.kind}

    def _check_reference(self, p, kind: str, payload) -> None:
        """The reference ``p`` would fly for this request, through the flight envelope's checks."""
        from groundstation.planning.reference.flight_envelope import (
            is_speed_or_tilt_problem,
            reference_problems,
            sample_timeline,
        )

        try:
            timeline = p.commanded_timeline("goto" if kind == "goto" else "trajectory", payload)
        except ValueError as exc:
            raise ApiError(f"{kind} refused: {exc}") from None
        problems = reference_problems(self.envelope, sample_timeline(timeline), 0.0, self._obstacle_tuple())
        if kind != "goto":
            from groundstation.config.station_config import flight_limits
            from groundstation.planning.reference.mission_timeline import trajectory_problem

            # the configuration's feasibility check too: what the planner's bounds allow, with the
            # figure that fits (planning/reference/trajectory_feasibility.py)
            problem = trajectory_problem(payload, flight_limits(self.config))
            if problem:
                problems = [problem] + [x for x in problems if not is_speed_or_tilt_problem(x)]
        if problems:
            raise ApiError(f"{kind} refused for {p.name}: the reference cannot be flown as asked: "
                           + "; ".join(problems))

    def _inside(self, p: tuple[float, float, float], key: str) -> None:
        lo, hi = self.config.safety.geofence_lower, self.config.safety.geofence_upper
        if not all(lo[k] + 0.1 <= p[k] <= hi[k] - 0.1 for k in range(3)):
            raise ApiError(f"{key} {list(p)} is outside the geofence (0.1 m inside {list(lo)}..{list(hi)})")

    # ----------------------------------------------------------------------------- obstacles
    def _add_obstacle(self, request: dict) -> dict:
        from groundstation.planning.reference.flight_envelope import obstacle_problems
        from groundstation.planning.scene.obstacles import Ellipsoid

        name = request.get("name")
        if not isinstance(name, str) or not 0 < len(name) <= 40:
            raise ApiError("name must be a string of 1..40 characters")
        try:
            e = Ellipsoid(_vec3(request, "centre"), _vec3(request, "half_axes"))
        except ValueError as exc:
            raise ApiError(str(exc)) from None
        scene = dict(self.obstacles)
        scene[name] = e
        keep_clear = [point for p in self.pipelines for point in p.envelope_points()]
        problems = obstacle_problems(self.envelope, tuple(scene.values()), keep_clear, tuple(scene),
                                     clear_of=(list(scene).index(name),))
        if problems:
            raise ApiError(f"add_obstacle {name!r} refused: " + "; ".join(problems))
        self.obstacles = scene
        self._push_obstacles()
        return {"obstacles": sorted(self.obstacles)}

    def _obstacle_tuple(self) -> tuple:
        return tuple(self.obstacles.values())

    def _push_obstacles(self) -> None:
        obstacles = self._obstacle_tuple()
        for i in range(len(self.pipelines)):
            self.fleet.submit(i, ObstacleUpdate(obstacles))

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

"""The ground station's configuration: a TOML file validated into typed, frozen objects.

Every error names the file, the key (``drones[1].trajectory.radius_m``) and what was expected,
and is raised before anything connects or flies. Unknown keys are errors (a typo must not
silently leave a default in place). Defaults live here and only here.

Layout of a file (configs/sim.toml is the annotated default, configs/lab.example.toml the one for
real hardware)::

    [station]   control_rate_hz, planner_rate_hz, extpose_rate_hz
    [mocap]     server, interface, multicast, multicast_group, command_port, up_axis, version,
                expected_rate_hz
    [radio]     connect_timeout_s, reconnect, protocol ("legacy" | "inline": every Crazyradio's default)
    [[radios]]  index (a radio://N's N, or a dongle's serial), protocol, capacity_pps (one Crazyradio)
    [safety]    geofence_lower/upper [m], mocap_timeout_s, descent_speed_mps, low_battery_v, ...
    [mission]   takeoff_height_m, takeoff_speed_mps, landing_speed_mps, hover_before_s, ...
    [planner]   response_lambda [1/s] (Λ of (6.1)), estimate_lambda (Algorithm 3)
    [[drones]]  name, uri, rigid_body, start, start_yaw_deg, estimator ("kf" | "esekf"),
                trajectory = {kind = ..., yaw_deg, yaw_mode}, payload_grams, firmware,
                radio (the Crazyradio a udp:// or sim:// drone shares in simulation),
                rotor_lag_s (what the thrust lead compensates; 0: none)

Drones on radios: several ``radio://N/...`` URIs with the same N share one Crazyradio (cflib
serialises their links through one thread per dongle); they must be on one channel (cflib: its
``sbs_swarm_interface`` guide), and each radio's packets must fit its capacity
(drivers/crazyradio/radio_capacity.py: the figures and where they come from): a configuration
over a radio's capacity is refused with the numbers (:func:`radio_groups`, the budget in
``_check_radio_budget``); groundstation/station/radio_budget.py warns above 75 % and reports.
    [[obstacles]] centre, half_axes [m] (ellipsoids (6.12))
    [outputs]   rerun ("none" | "save" | "spawn" | "connect" | "serve"), rrd_path, summary_json
    [sim]       duration_s, seed, mocap_noise_m, onboard_estimator, mocap_latency_s, radio_latency_s,
                plant_rotor_lag_s, [[sim.faults]] (simulation only)
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.control.position.rotor_lag_lead import MAX_ROTOR_LAG_S
from groundstation.drivers.crazyradio.link import LinkConfig, log_block_periods_ms
from groundstation.drivers.crazyradio.radio_capacity import PROFILES, LinkDemand, RadioProfile, radio_load
from groundstation.planning.reference.trajectory_feasibility import FlightLimits
from groundstation.planning.scene.obstacles import Ellipsoid

TRAJECTORY_KINDS = ("hover", "helix", "figure8", "waypoints")
TRAJECTORY_KEYS: dict[str, tuple[str, ...]] = {
    "hover": ("position", "duration_s"),
    "helix": ("centre", "radius_m", "frequency_hz", "climb_mps", "duration_s"),
    "figure8": ("centre", "half_length_m", "half_width_m", "period_s", "duration_s"),
    "waypoints": ("points", "max_speed_mps", "dwell_s", "duration_s"),
}
"""The keys each trajectory kind reads (planning/reference/mission_timeline.py): any other is an error, not a
default flown in its place (a figure-eight given ``radius_m`` flew its own size). Every kind also
reads the yaw keys :data:`YAW_KEYS`."""
YAW_KEYS = ("yaw_deg", "yaw_mode")
"""A trajectory's yaw reference: ``yaw_deg`` a constant heading [deg, −180..180] (left out: the
heading the drone took off with), ``yaw_mode`` ``constant`` (default) or ``along_path`` (facing the
path's horizontal velocity; not with ``yaw_deg``, not for a hover)."""
YAW_MODES = ("constant", "along_path")
for _kind in TRAJECTORY_KEYS:
    TRAJECTORY_KEYS[_kind] = (*TRAJECTORY_KEYS[_kind], *YAW_KEYS)
MAX_WAYPOINTS = 500
"""A waypoints trajectory's points at most (an API request is checked inside the control loop)."""
ESTIMATORS = ("kf", "esekf")
"""``[[drones]] estimator``: ``kf`` the position/attitude-drift KF (Algorithm 2, driven by the
commanded thrust and attitude), ``esekf`` the ESEKF (Algorithm 1, driven by the IMU telemetry)."""
FIRMWARE_BUILDS = ("release", "uncompensated")
"""``[[drones]] firmware``: ``release`` is Bitcraze's build with ``CONFIG_ENABLE_THRUST_BAT_COMPENSATED``
on (its default, ``Kconfig``: the thrust command is linear in force and the firmware corrects for the
battery itself, ``motors.c``); ``uncompensated`` is a build with it off (the command is a raw PWM
ratio: the thrust falls with the battery and the station corrects for it)."""
SIM_ONBOARD_ESTIMATORS = ("complementary", "kalman")
MOCAP_VERSIONS = ("3.0", "3.1", "4.0", "4.1", "4.2")
RERUN_OUTPUTS = ("none", "save", "spawn", "connect", "serve")
FAULT_KEYS: dict[str, tuple[str, ...]] = {
    "mocap_dropout": ("duration_s",),
    "radio_silence": ("duration_s",),
    "link_close": ("duration_s",),
    "packet_loss": ("duration_s", "value"),
    "battery_sag": ("duration_s", "value"),
    "wind": ("duration_s", "vector"),
    "mocap_glitch": ("duration_s", "vector"),
    "emergency_stop": (),
    "land": (),
}
"""Each fault kind's own keys besides ``kind``, ``start_s`` and ``drone`` (the commands happen at
``start_s``: they have no duration). Any other is an error (a ``wind`` given ``value`` flew with no
force)."""
FAULT_KINDS = (
    "mocap_dropout",
    "radio_silence",
    "link_close",
    "packet_loss",
    "battery_sag",
    "wind",
    "mocap_glitch",
    "emergency_stop",
    "land",
)


class ConfigError(ValueError):
    """A configuration that cannot be flown; the message names the file and the key."""


# ------------------------------------------------------------------------------- readers
def _finite_number(v: Any) -> bool:
    """A TOML int or float usable as a float (TOML integers are unbounded: 10**400 is not)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    if isinstance(v, int):
        return abs(v) < 1e300
    return math.isfinite(v)


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


class _Table:
    """One TOML table being read: hands out typed values and remembers which keys were used."""

    def __init__(self, data: Mapping[str, Any], where: str, source: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: {where or 'the file'} must be a table, got {type(data).__name__}")
        self.data, self.where, self.source = data, where, source
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, message: str) -> ConfigError:
        return ConfigError(f"{self.source}: {self._key(key)}: {message}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = None) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def number(
        self,
        key: str,
        default: float,
        *,
        low: float = -math.inf,
        high: float = math.inf,
        low_open: bool = False,
    ) -> float:
        v = self.raw(key, default)
        if not _finite_number(v):
            raise self.fail(key, f"expected a finite number, got {_short(v)}")
        v = float(v)
        if v < low or v > high or (low_open and v == low):
            bound = f"> {low}" if low_open else f">= {low}"
            raise self.fail(key, f"expected a number {bound} and <= {high}, got {v}")
        return v

    def integer(self, key: str, default: int, *, low: int = 0, high: int = 2**31) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= high:
            raise self.fail(key, f"expected an integer in {low}..{high}, got {v!r}")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, f"expected true or false, got {v!r}")
        return v

    def string(self, key: str, default: str | None, *, choices: Sequence[str] | None = None) -> str:
        v = self.raw(key, default)
        if v is None:
            raise self.fail(key, "is required")
        if not isinstance(v, str):
            raise self.fail(key, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(key, f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def vec3(self, key: str, default: Sequence[float] | None) -> tuple[float, float, float]:
        v = self.raw(key, default)
        if v is None:
            raise self.fail(key, "is required (three numbers [x, y, z])")
        if (
            not isinstance(v, list | tuple)
            or len(v) != 3
            or not all(_finite_number(x) for x in v)
        ):
            raise self.fail(key, f"expected three finite numbers [x, y, z], got {v!r}")
        return (float(v[0]), float(v[1]), float(v[2]))

    def table(self, key: str) -> _Table:
        v = self.raw(key, {})
        if not isinstance(v, Mapping):
            raise self.fail(key, f"expected a table, got {v!r}")
        return _Table(v, self._key(key), self.source)

    def tables(self, key: str) -> list[_Table]:
        v = self.raw(key, [])
        if not isinstance(v, list) or not all(isinstance(x, Mapping) for x in v):
            raise self.fail(key, f"expected an array of tables ([[{key}]]), got {v!r}")
        return [_Table(x, f"{self._key(key)}[{i}]", self.source) for i, x in enumerate(v)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(
                f"{self.source}: unknown key{'s' if len(unknown) > 1 else ''} "
                f"{', '.join(self._key(k) for k in unknown)}"
            )


# ------------------------------------------------------------------------------- the objects
@dataclass(frozen=True)
class StationConfig:
    control_rate_hz: float = 100.0
    """The per-drone control loop (estimator, SMC, setpoint) [Hz]."""
    planner_rate_hz: float = 10.0
    """The MPC's 1 / T_s [Hz]; a divisor of the control rate (SPEC §5.6 leaves T_s open, [A-35])."""
    extpose_rate_hz: float = 50.0
    """How often the mocap pose goes to the drone as ``send_extpose`` [Hz] (0: never)."""
    tick_on_mocap: bool = False
    """Real time: run each tick when Motive's frame arrives (the clock only as a fallback), so a
    pose is used the moment it lands; needs Motive at the control rate (mocap.expected_rate_hz)."""
    planner_process: bool = True
    """Real time: the MPC planners run in a worker process, on the second core, so that ten drones'
    plans do not share the loop's core (``sim --fast`` plans inline; both give the same plans)."""
    overload_land_fraction: float = 0.5
    """Real time: the fleet lands when the loop has run less than this share of its ticks (over a
    1 s window) for ``overload_land_after_s`` while a drone flies (0: never); under 0.9 it warns.
    groundstation/station/loop_clock.py."""
    overload_land_after_s: float = 2.0
    """How long [s] the loop may run under ``overload_land_fraction`` before the fleet lands."""


@dataclass(frozen=True)
class MocapConfig:
    server: str = "127.0.0.1"
    interface: str = "127.0.0.1"
    multicast: bool = False
    multicast_group: str = "239.255.42.99"
    command_port: int = 1510
    up_axis: str = "z"
    version: str | None = None
    expected_rate_hz: float = 120.0
    accept_only_server: bool = True
    """Drop NatNet datagrams from any address but ``server``'s (and replies from any port but its
    command port): NatNet has no authentication. Off for a Motive PC that streams from another of its
    addresses (several network cards)."""


@dataclass(frozen=True)
class RadioConfig:
    """The Crazyflie links (cflib), every drone alike."""

    connect_timeout_s: float = 30.0
    """The longest wait [s] for a connect to complete (TOCs and parameter values): a first connect
    over radio to current firmware fetches about 1000 TOC entries one request at a time; a cached
    one (``groundstation check`` fills the cache) takes well under a second."""
    reconnect: bool = True
    """Open a link again at once when cflib closes it (its radio driver gives up after a dropout)."""
    protocol: str = "legacy"
    """Every Crazyradio's capacity profile unless ``[[radios]]`` says otherwise
    (drivers/crazyradio/radio_capacity.py ``PROFILES``): ``legacy`` the legacy USB protocol cflib
    0.1.34 speaks (about 400 packets/s for one link, 200 shared); ``inline`` a Crazyradio 2.0 in
    inline mode (firmware >= 5.1; about 1370 packets/s shared; cflib does not speak it yet)."""


@dataclass(frozen=True)
class DongleConfig:
    """One Crazyradio (a ``[[radios]]`` table): its capacity, where it differs from ``[radio]``'s."""

    index: int | str
    """The dongle: a ``radio://N/...`` URI's N (or its serial), or a simulated drone's ``radio``."""
    protocol: str | None = None
    """Its capacity profile (None: ``[radio] protocol``)."""
    capacity_pps: float | None = None
    """Its measured capacity [packets/s], in place of the profile's figures."""


@dataclass(frozen=True)
class SafetyConfig:
    geofence_lower: tuple[float, float, float] = (-2.0, -2.0, 0.0)
    geofence_upper: tuple[float, float, float] = (2.0, 2.0, 2.5)
    """The box every drone must stay in [m, world]: its walls and ceiling are planner planes (6.27)."""
    mocap_timeout_s: float = 0.25
    """No fresh pose for this long in flight: level attitude and a controlled descent."""
    descent_speed_mps: float = 0.3
    """The blind descent's speed [m/s] (open loop on the thrust map)."""
    hold_s: float = 2.0
    """How long a failsafe hold lasts before the landing."""
    low_battery_v: float = 3.2
    """Below this (for ``low_battery_s``) a flying drone lands [V]."""
    low_battery_s: float = 1.0
    ready_battery_v: float = 3.6
    """A drone below this is not ready to take off [V]."""
    planner_fallback_s: float = 1.0
    """The planner braking to hover for this long makes the drone land."""
    max_tilt_deg: float = 25.0
    landed_zero_thrust_s: float = 2.5
    """Zero thrust kept after landing, past the firmware's 2 s flying window, before notify-stop."""
    geofence_cutoff_m: float = 0.5
    """A drone that mocap sees this far beyond the geofence [m], in any airborne state, has its
    motors cut (emergency): the last resort when braking and the pull back inside did not hold it."""


@dataclass(frozen=True)
class MissionConfig:
    takeoff_height_m: float = 1.0
    takeoff_speed_mps: float = 0.4
    landing_speed_mps: float = 0.3
    hover_before_s: float = 1.0
    """Hover at the take-off height before the trajectory starts."""
    transfer_speed_mps: float = 0.4
    """Speed of the minimum-jerk moves between take-off point, trajectory and landing point."""
    autostart: bool = True
    """Take off as soon as the drone is ready (simulation and scripted flights); False: wait for the
    API's takeoff command."""


@dataclass(frozen=True)
class PlannerConfig:
    response_lambda: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Λ of the (6.1) velocity response that the SMC's reference model imposes [1/s]."""
    initial_lambda: tuple[float, float, float] | None = None
    """The MPC's initial Λ_c (default: ``response_lambda``); the thesis scenario starts at I."""
    estimate_lambda: bool = False
    """Estimate Λ_c online with Algorithm 3 and re-discretise the MPC when it moved by > 5 %."""
    max_speed_mps: float = 1.0
    """|u| bound of the MPC [m/s] (u_max = V_max)."""


@dataclass(frozen=True)
class TrajectoryConfig:
    kind: str = "hover"
    position: tuple[float, float, float] | None = None
    """hover: where (default: above the start at the take-off height)."""
    centre: tuple[float, float, float] = (0.0, 0.0, 1.0)
    radius_m: float = 0.5
    frequency_hz: float = 0.1
    climb_mps: float = 0.0
    half_length_m: float = 1.0
    half_width_m: float = 0.5
    period_s: float = 12.0
    points: tuple[tuple[float, float, float], ...] = ()
    max_speed_mps: float = 0.5
    dwell_s: float = 0.0
    duration_s: float = 10.0
    """How long the trajectory (or the hover) is flown [s]."""
    yaw_deg: float | None = None
    """A constant heading [deg] (None: the heading the drone took off with); :data:`YAW_KEYS`."""
    yaw_mode: str = "constant"
    """``constant`` or ``along_path`` (facing the path's horizontal velocity)."""


@dataclass(frozen=True)
class DroneConfig:
    name: str
    uri: str
    rigid_body: str | int
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where the drone stands before take-off [m] (the simulator puts it there; in the lab the check
    compares it with mocap)."""
    estimator: str = "kf"
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    payload_grams: float = 0.0
    """Simulation only: extra mass carried (the robustness scenario)."""
    firmware: str = "release"
    """The firmware build it runs (:data:`FIRMWARE_BUILDS`); the simulator builds its firmware so."""
    start_yaw_deg: float = 0.0
    """Simulation: the heading [deg, −180..180] the drone stands at before take-off (the lab reads it
    from mocap; the station flies from whatever heading it finds)."""
    radio: int | str | None = None
    """The Crazyradio its link goes through: a ``radio://N/...`` URI's N (the dongle's serial for
    ``radio://<serial>/...``), or ``[[drones]] radio`` for a ``udp://`` or ``sim://`` drone (the
    simulated radio it shares; the simulator models a shared radio's capacity, latency and loss).
    None: a radio of its own (a udp:// or sim:// drone given none)."""
    rotor_lag_s: float = 0.0
    """The rotors' lag [s] the station's thrust lead compensates (control/position/rotor_lag_lead.py);
    0 (the default): none. Published Crazyflie 2.x figures are 50-140 ms (SPEC §1.6 [D]); without
    the lead the height loop keeps its margin up to about 100 ms rotors (120 ms on a sagging
    battery), so set it for slower (worn) motors: 0.07 flies 50-140 ms plants in simulation, at
    twice the thrust command's noise (docs/hardware.md)."""


@dataclass(frozen=True)
class OutputsConfig:
    rerun: str = "save"
    rrd_path: str = "runs/latest.rrd"
    rerun_url: str = "rerun+http://127.0.0.1:9876/proxy"
    summary_json: str | None = None


@dataclass(frozen=True)
class ApiConfig:
    """The ZeroMQ API (groundstation/api/station_api.py): commands on a ROUTER, states and events on a PUB."""

    enabled: bool = True
    command_endpoint: str = "tcp://127.0.0.1:7770"
    publish_endpoint: str = "tcp://127.0.0.1:7771"
    keys_dir: str | None = None
    """CurveZMQ keys (groundstation keygen DIR): required to bind anything but loopback."""


@dataclass(frozen=True)
class FaultConfig:
    kind: str
    start_s: float
    duration_s: float = math.inf
    drone: str | None = None
    """None: every drone."""
    value: float = 0.0
    """packet_loss: the loss ratio; battery_sag: the voltage [V]."""
    vector: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """wind: the force [N, world]; mocap_glitch: the offset [m] of the bad poses."""


@dataclass(frozen=True)
class SimConfig:
    duration_s: float = 40.0
    seed: int = 1
    mocap_noise_m: float = 5e-4
    faults: tuple[FaultConfig, ...] = ()
    onboard_estimator: str = "complementary"
    """The simulated firmwares' ``stabilizer.estimator`` at boot: ``complementary`` (1) or ``kalman`` (2:
    the station then sets it up and resets it from mocap, as on a real Crazyflie)."""
    mocap_latency_s: float = 0.004
    """Lockstep: a mocap frame reaches the station this long after its mid-exposure [s] (the
    simulated Motive's exposure-to-transmit latency, ``MotiveConfig.latency_s``); frames are exposed
    at ``[mocap] expected_rate_hz`` on their own schedule, so a tick uses a pose 4-12 ms old at 120 Hz,
    as the real-time service does."""
    radio_latency_s: float = 0.005
    """Lockstep: a packet the station sends reaches the firmware this long after the tick [s]: the
    simulated legacy Crazyradio's mean uplink wait for one drone (docs/BENCHMARKS.md, bench fleet's
    shared-radio table: 5.1 ms; inline 1.2 ms)."""
    plant_rotor_lag_s: float = 0.07
    """The simulated drones' rotor lag [s] (control/vehicle/params.py ``motor_with_time_constants``;
    published Crazyflie 2.x figures 50-140 ms, SPEC §1.6 [D]): a plant slower or faster than the one
    the station's thrust lead is set for (``[[drones]] rotor_lag_s``)."""


@dataclass(frozen=True)
class Config:
    station: StationConfig
    mocap: MocapConfig
    safety: SafetyConfig
    mission: MissionConfig
    planner: PlannerConfig
    drones: tuple[DroneConfig, ...]
    obstacles: tuple[Ellipsoid, ...]
    outputs: OutputsConfig
    sim: SimConfig
    api: ApiConfig = field(default_factory=ApiConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    radios: tuple[DongleConfig, ...] = ()
    """``[[radios]]``: the Crazyradios whose capacity differs from ``[radio] protocol``'s."""
    source: str = "<defaults>"
    name: str = ""

    def drone(self, name: str) -> DroneConfig:
        for d in self.drones:
            if d.name == name:
                return d
        raise KeyError(name)


# ------------------------------------------------------------------------------- parsing
def load_config(path: str | Path) -> Config:
    """Read and validate a configuration file; raises :class:`ConfigError` naming file and key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the configuration: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}): save the file as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse_config(data, str(p), name=p.stem)


def parse_config(data: Mapping[str, Any], source: str = "<config>", name: str = "") -> Config:
    root = _Table(data, "", source)
    station = _station(root.table("station"))
    mocap = _mocap(root.table("mocap"))
    safety = _safety(root.table("safety"))
    mission = _mission(root.table("mission"))
    planner = _planner(root.table("planner"))
    drones = tuple(_drone(t) for t in root.tables("drones"))
    obstacles = tuple(_obstacle(t) for t in root.tables("obstacles"))
    outputs = _outputs(root.table("outputs"))
    sim = _sim(root.table("sim"), {d.name for d in drones})
    api = _api(root.table("api"))
    radio = _radio(root.table("radio"))
    radios = tuple(_dongle(t) for t in root.tables("radios"))
    root.done()
    cfg = Config(station, mocap, safety, mission, planner, drones, obstacles, outputs, sim, api, radio,
                 radios, source, name)
    _cross_checks(cfg)
    return cfg


def _station(t: _Table) -> StationConfig:
    c = StationConfig(
        t.number("control_rate_hz", 100.0, low=10.0, high=500.0),
        t.number("planner_rate_hz", 10.0, low=1.0, high=100.0),
        t.number("extpose_rate_hz", 50.0, low=0.0, high=500.0),
        t.boolean("tick_on_mocap", False),
        t.boolean("planner_process", True),
        t.number("overload_land_fraction", 0.5, low=0.0, high=0.9),
        t.number("overload_land_after_s", 2.0, low=0.1, high=60.0),
    )
    t.done()
    ratio = c.control_rate_hz / c.planner_rate_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise t.fail(
            "planner_rate_hz",
            f"must divide the control rate {c.control_rate_hz} Hz, got {c.planner_rate_hz} Hz",
        )
    return c


def _mocap(t: _Table) -> MocapConfig:
    version = t.raw("version", None)
    if version is not None and version not in MOCAP_VERSIONS:
        raise t.fail("version", f"expected one of {', '.join(MOCAP_VERSIONS)} (a string), got {version!r}")
    c = MocapConfig(
        t.string("server", "127.0.0.1"),
        t.string("interface", "127.0.0.1"),
        t.boolean("multicast", False),
        t.string("multicast_group", "239.255.42.99"),
        t.integer("command_port", 1510, low=1, high=65535),
        t.string("up_axis", "z", choices=("y", "z")),
        version,
        t.number("expected_rate_hz", 120.0, low=1.0, high=1000.0),
        t.boolean("accept_only_server", True),
    )
    t.done()
    import ipaddress

    try:
        interface = ipaddress.IPv4Address(c.interface)
    except ValueError:
        raise t.fail("interface", f"expected this computer's IPv4 address on Motive's network (or "
                                  f"0.0.0.0 for any), got {c.interface!r}") from None
    try:
        server = ipaddress.ip_address(c.server)
    except ValueError:
        server = None                          # a host name: resolved when the client connects
    if interface.is_loopback and server is not None and not server.is_loopback:
        raise t.fail("interface", f"{c.interface} (loopback) cannot reach the Motive server {c.server}: "
                                  "set it to this computer's address on Motive's network, or 0.0.0.0")
    return c


def _radio(t: _Table) -> RadioConfig:
    c = RadioConfig(
        t.number("connect_timeout_s", 30.0, low=1.0, high=300.0),
        t.boolean("reconnect", True),
        t.string("protocol", "legacy", choices=tuple(PROFILES)),
    )
    t.done()
    return c


def _dongle_key(t: _Table, key: str) -> int | str:
    """A Crazyradio's key as a URI names it: an index 0..255, or a serial (letters and digits)."""
    v = t.raw(key, None)
    if isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255:
        return v
    if isinstance(v, str) and v.isalnum() and not v.isdigit():
        return v.upper()
    raise t.fail(key, f"expected a Crazyradio index 0..255 (radio://N/...'s N) or a dongle serial, got "
                      f"{_short(v)}")


def _dongle(t: _Table) -> DongleConfig:
    index = _dongle_key(t, "index")
    capacity = t.number("capacity_pps", 1.0, low=1.0, high=10000.0) if t.has("capacity_pps") else None
    c = DongleConfig(index, t.string("protocol", "legacy", choices=tuple(PROFILES)) if t.has("protocol")
                     else None, capacity)
    t.done()
    return c


@dataclass(frozen=True)
class RadioUri:
    """A ``radio://`` URI as cflib reads it (``cflib/crtp/radiodriver.py`` ``parse_uri``)."""

    dongle: int | str
    """The Crazyradio: its index, or its serial (upper case)."""
    channel: int
    datarate: str
    """``250K``, ``1M`` or ``2M``."""
    address: int
    """The 40-bit radio address."""


DATARATES = ("250K", "1M", "2M")


def link_uri_problem(uri: str) -> str | None:
    """Why ``uri`` is not a link cflib can open (``radio://`` as :func:`parse_radio_uri` reads it,
    ``udp://HOST:PORT`` with a port in 1..65535, ``usb://N``), or None: said before cflib sees it,
    which otherwise fails in its thread ("'NoneType' object cannot be interpreted as an integer")."""
    if uri.startswith("radio://"):
        try:
            parse_radio_uri(uri)
        except ValueError as exc:
            return str(exc)
        return None
    if uri.startswith("udp://"):
        host, _, port = uri[len("udp://"):].rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            return f"{uri!r}: expected udp://HOST:PORT with a port in 1..65535 (udp://127.0.0.1:19850)"
        return None
    if uri.startswith("usb://"):
        return None if uri[len("usb://"):].isdigit() else f"{uri!r}: expected usb://N (N the device index)"
    return (f"{uri!r}: expected a cflib URI (radio://0/80/2M/E7E7E7E701, udp://127.0.0.1:19850, "
            "usb://0)")


def parse_radio_uri(uri: str) -> RadioUri:
    """``radio://<index or serial>/<channel>/<datarate>/<address>[?rate_limit=N]``, with cflib's
    defaults for a part left out (channel 2, 2M, E7E7E7E7E7); ValueError naming the part for what
    cflib would misread (it takes an unknown data rate for 2M, and a bad address raises in its
    thread)."""
    from urllib.parse import parse_qs, urlparse

    if not uri.startswith("radio://"):
        raise ValueError(f"not a radio:// URI: {uri!r}")
    parsed = urlparse(uri)
    netloc = parsed.netloc
    if len(netloc) < 10 and netloc.isdigit():
        dongle: int | str = int(netloc)
        if dongle > 255:
            raise ValueError(f"{uri!r}: Crazyradio index {dongle}: expected 0..255")
    elif netloc.isalnum() and netloc:
        dongle = netloc.upper()
    else:
        raise ValueError(f"{uri!r}: expected the Crazyradio's index or serial after radio://, got {netloc!r}")
    parts = [p for p in parsed.path.strip("/").split("/") if p] if parsed.path.strip("/") else []
    if len(parts) > 3:
        raise ValueError(f"{uri!r}: expected radio://N/channel/datarate/address, got {len(parts)} parts "
                         "after the radio")
    channel = 2
    if parts:
        if not parts[0].isdigit() or not 0 <= int(parts[0]) <= 125:
            raise ValueError(f"{uri!r}: channel {parts[0]!r}: expected an integer 0..125")
        channel = int(parts[0])
    datarate = "2M"
    if len(parts) > 1:
        if parts[1] not in DATARATES:
            raise ValueError(f"{uri!r}: data rate {parts[1]!r}: expected one of {', '.join(DATARATES)}")
        datarate = parts[1]
    address = 0xE7E7E7E7E7
    if len(parts) > 2:
        text = parts[2]
        if not 1 <= len(text) <= 10 or any(ch not in "0123456789abcdefABCDEF" for ch in text):
            raise ValueError(f"{uri!r}: address {text!r}: expected up to 10 hexadecimal digits "
                             "(E7E7E7E701)")
        address = int(text, 16)
    query = parse_qs(parsed.query, keep_blank_values=True)
    for key, values in query.items():
        if key != "rate_limit" or not all(v.isdigit() and int(v) > 0 for v in values):
            raise ValueError(f"{uri!r}: query {key}={values[0] if values else ''}: cflib reads only "
                             "rate_limit=N (packets/s, N > 0)")
    return RadioUri(dongle, channel, datarate, address)


def _safety(t: _Table) -> SafetyConfig:
    lo, hi = t.vec3("geofence_lower", (-2.0, -2.0, 0.0)), t.vec3("geofence_upper", (2.0, 2.0, 2.5))
    if any(h - low < 0.5 for low, h in zip(lo, hi, strict=True)):
        raise t.fail(
            "geofence_upper",
            f"must exceed geofence_lower by at least 0.5 m on every axis, got "
            f"lower {list(lo)}, upper {list(hi)}",
        )
    c = SafetyConfig(
        lo,
        hi,
        t.number("mocap_timeout_s", 0.25, low=0.02, high=5.0),
        t.number("descent_speed_mps", 0.3, low=0.05, high=1.0),
        t.number("hold_s", 2.0, low=0.0, high=60.0),
        t.number("low_battery_v", 3.2, low=2.5, high=4.2),
        t.number("low_battery_s", 1.0, low=0.0, high=30.0),
        t.number("ready_battery_v", 3.6, low=2.5, high=4.3),
        t.number("planner_fallback_s", 1.0, low=0.1, high=30.0),
        t.number("max_tilt_deg", 25.0, low=5.0, high=45.0),
        t.number("landed_zero_thrust_s", 2.5, low=2.1, high=30.0),
        t.number("geofence_cutoff_m", 0.5, low=0.1, high=5.0),
    )
    t.done()
    if c.ready_battery_v < c.low_battery_v:
        raise t.fail(
            "ready_battery_v",
            f"must be at least low_battery_v ({c.low_battery_v} V), got {c.ready_battery_v} V",
        )
    return c


def _mission(t: _Table) -> MissionConfig:
    c = MissionConfig(
        t.number("takeoff_height_m", 1.0, low=0.2, high=5.0),
        t.number("takeoff_speed_mps", 0.4, low=0.05, high=2.0),
        t.number("landing_speed_mps", 0.3, low=0.05, high=1.0),
        t.number("hover_before_s", 1.0, low=0.0, high=60.0),
        t.number("transfer_speed_mps", 0.4, low=0.05, high=2.0),
        t.boolean("autostart", True),
    )
    t.done()
    return c


def _planner(t: _Table) -> PlannerConfig:
    lam = t.vec3("response_lambda", (1.0, 1.0, 1.0))
    init = t.vec3("initial_lambda", None) if t.has("initial_lambda") else None
    for key, value in (("response_lambda", lam), ("initial_lambda", init)):
        if value is not None and not all(0.05 <= x <= 20.0 for x in value):
            raise t.fail(key, f"expected three time constants in 0.05..20 1/s, got {list(value)}")
    c = PlannerConfig(
        lam, init, t.boolean("estimate_lambda", False), t.number("max_speed_mps", 1.0, low=0.1, high=5.0)
    )
    t.done()
    return c


def _trajectory(t: _Table) -> TrajectoryConfig:
    kind = t.string("kind", "hover", choices=TRAJECTORY_KINDS)
    _only_keys(t, ("kind", *TRAJECTORY_KEYS[kind]), f"a {kind!r} trajectory")
    points: tuple[tuple[float, float, float], ...] = ()
    if kind == "waypoints":
        raw = t.raw("points", None)
        if not isinstance(raw, list) or not raw:
            raise t.fail("points", f"waypoints need a non-empty list of [x, y, z] points, got {_short(raw)}")
        if len(raw) > MAX_WAYPOINTS:
            raise t.fail("points", f"at most {MAX_WAYPOINTS} waypoints, got {len(raw)}")
        pts = _Table({f"points[{i}]": p for i, p in enumerate(raw)}, t.where, t.source)
        points = tuple(pts.vec3(f"points[{i}]", None) for i in range(len(raw)))
    position = t.vec3("position", None) if t.has("position") else None
    c = TrajectoryConfig(
        kind,
        position,
        t.vec3("centre", (0.0, 0.0, 1.0)),
        t.number("radius_m", 0.5, low=0.0, high=10.0, low_open=True),
        t.number("frequency_hz", 0.1, low=0.0, high=2.0, low_open=True),
        t.number("climb_mps", 0.0, low=-1.0, high=1.0),
        t.number("half_length_m", 1.0, low=0.0, high=10.0, low_open=True),
        t.number("half_width_m", 0.5, low=0.0, high=10.0, low_open=True),
        t.number("period_s", 12.0, low=1.0, high=600.0),
        points,
        t.number("max_speed_mps", 0.5, low=0.05, high=3.0),
        t.number("dwell_s", 0.0, low=0.0, high=60.0),
        t.number("duration_s", 10.0, low=0.0, high=3600.0),
        t.number("yaw_deg", 0.0, low=-180.0, high=180.0) if t.has("yaw_deg") else None,
        t.string("yaw_mode", "constant", choices=YAW_MODES),
    )
    if c.yaw_mode == "along_path" and c.yaw_deg is not None:
        raise t.fail("yaw_deg", "a heading along the path leaves no room for a constant yaw_deg: give "
                                "one or the other")
    if c.yaw_mode == "along_path" and kind == "hover":
        raise t.fail("yaw_mode", "a hover has no path to face along: use yaw_deg for its heading")
    t.done()
    return c


def _drone(t: _Table) -> DroneConfig:
    name = t.string("name", None)
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise t.fail("name", f"expected a short name of letters, digits, '-' or '_', got {name!r}")
    uri = t.string("uri", None)
    if not uri.startswith(("radio://", "udp://", "usb://", "sim://")):
        raise t.fail(
            "uri",
            f"expected a cflib URI (radio://0/80/2M/E7E7E7E701, udp://127.0.0.1:19850) "
            f"or sim://, got {uri!r}",
        )
    if uri.startswith("udp://") and (problem := link_uri_problem(uri)):
        raise t.fail("uri", problem)   # radio:// URIs are read (and refused) by _drone_radio
    body = t.raw("rigid_body", name)
    if isinstance(body, bool) or not isinstance(body, str | int) or body == "":
        raise t.fail("rigid_body", f"expected Motive's rigid-body name or streaming id, got {body!r}")
    traj = _trajectory(t.table("trajectory"))
    c = DroneConfig(
        name,
        uri,
        body,
        t.vec3("start", (0.0, 0.0, 0.0)),
        t.string("estimator", "kf", choices=ESTIMATORS),
        traj,
        t.number("payload_grams", 0.0, low=0.0, high=15.0),
        t.string("firmware", "release", choices=FIRMWARE_BUILDS),
        t.number("start_yaw_deg", 0.0, low=-180.0, high=180.0),
        _drone_radio(t, uri),
        t.number("rotor_lag_s", 0.0, low=0.0, high=MAX_ROTOR_LAG_S),
    )
    t.done()
    return c


def _drone_radio(t: _Table, uri: str) -> int | str | None:
    """The drone's Crazyradio: a radio:// URI's (a ``radio`` key must agree with it), or a udp://
    or sim:// drone's ``radio`` key (the simulated radio it shares); else None (its own)."""
    given = _dongle_key(t, "radio") if t.has("radio") else None
    if uri.startswith("radio://"):
        try:
            parsed = parse_radio_uri(uri)
        except ValueError as exc:
            raise t.fail("uri", str(exc)) from None
        if given is not None and given != parsed.dongle:
            raise t.fail("radio", f"{given!r}, but its URI {uri!r} is on Crazyradio {parsed.dongle!r}: "
                                  "leave radio out for a radio:// drone (the URI says it)")
        return parsed.dongle
    if given is not None and not uri.startswith(("udp://", "sim://")):
        raise t.fail("radio", f"a {uri.split(':', 1)[0]}:// link has no Crazyradio; radio is for "
                              "simulated (udp://, sim://) drones")
    return given


def _obstacle(t: _Table) -> Ellipsoid:
    centre, axes = t.vec3("centre", None), t.vec3("half_axes", None)
    t.done()
    try:
        return Ellipsoid(centre, axes)
    except ValueError as exc:
        raise t.fail("half_axes", str(exc)) from None


def _outputs(t: _Table) -> OutputsConfig:
    summary = t.raw("summary_json", None)
    if summary is not None and not isinstance(summary, str):
        raise t.fail("summary_json", f"expected a path, got {summary!r}")
    c = OutputsConfig(
        t.string("rerun", "save", choices=RERUN_OUTPUTS),
        t.string("rrd_path", "runs/latest.rrd"),
        t.string("rerun_url", "rerun+http://127.0.0.1:9876/proxy"),
        summary,
    )
    t.done()
    return c


def _api(t: _Table) -> ApiConfig:
    keys = t.raw("keys_dir", None)
    if keys is not None and not isinstance(keys, str):
        raise t.fail("keys_dir", f"expected a directory path, got {keys!r}")
    c = ApiConfig(
        t.boolean("enabled", True),
        t.string("command_endpoint", "tcp://127.0.0.1:7770"),
        t.string("publish_endpoint", "tcp://127.0.0.1:7771"),
        keys,
    )
    t.done()
    for key in ("command_endpoint", "publish_endpoint"):
        ep = getattr(c, key)
        if not ep.startswith(("tcp://", "ipc://")):
            raise t.fail(key, f"expected a ZeroMQ endpoint such as tcp://127.0.0.1:7770, got {ep!r}")
    if c.command_endpoint == c.publish_endpoint and not c.command_endpoint.endswith(":*"):
        raise t.fail("publish_endpoint", "must differ from command_endpoint")
    return c


def _sim(t: _Table, names: set[str]) -> SimConfig:
    faults = []
    for f in t.tables("faults"):
        kind = f.string("kind", None, choices=FAULT_KINDS)
        _only_keys(f, ("kind", "start_s", "drone", *FAULT_KEYS[kind]), f"a {kind!r} fault")
        if "vector" in FAULT_KEYS[kind] and not any(f.vec3("vector", (0.0, 0.0, 0.0))):
            unit = "[N, world]" if kind == "wind" else "[m]"
            raise f.fail("vector", f"{kind} needs a non-zero vector {unit}, e.g. vector = [0.05, 0.0, 0.0]")
        drone = f.raw("drone", None)
        if drone is not None and not isinstance(drone, str):
            raise f.fail("drone", f"expected one drone's name (a string; leave it out for every drone), "
                                  f"got {_short(drone)}")
        if drone is not None and drone not in names:
            raise f.fail("drone", f"no drone named {drone!r} (drones: {', '.join(sorted(names))})")
        duration = f.raw("duration_s", None)
        fault = FaultConfig(
            kind,
            f.number("start_s", 0.0, low=0.0),
            math.inf if duration is None else f.number("duration_s", 0.0, low=0.0),
            drone,
            f.number("value", 0.0, low=0.0, high=5.0),
            f.vec3("vector", (0.0, 0.0, 0.0)),
        )
        if kind == "packet_loss" and not 0.0 < fault.value < 1.0:
            raise f.fail("value", f"packet_loss needs a loss ratio in (0, 1), got {fault.value}")
        if kind == "battery_sag" and not 2.5 <= fault.value <= 4.3:
            raise f.fail("value", f"battery_sag needs the sagged voltage in 2.5..4.3 V, got {fault.value}")
        f.done()
        faults.append(fault)
    c = SimConfig(
        t.number("duration_s", 40.0, low=1.0, high=7200.0),
        t.integer("seed", 1),
        t.number("mocap_noise_m", 5e-4, low=0.0, high=0.05),
        tuple(faults),
        t.string("onboard_estimator", "complementary", choices=SIM_ONBOARD_ESTIMATORS),
        t.number("mocap_latency_s", 0.004, low=0.0, high=0.1),
        t.number("radio_latency_s", 0.005, low=0.0, high=0.1),
        t.number("plant_rotor_lag_s", 0.07, low=0.02, high=MAX_ROTOR_LAG_S),
    )
    t.done()
    return c


def _only_keys(t: _Table, allowed: Sequence[str], what: str) -> None:
    """Refuse a key ``what`` does not read, naming the keys it does."""
    for key in t.data:
        if key not in allowed:
            raise t.fail(key, f"not a key of {what} (its keys: {', '.join(allowed)})")


def validate(cfg: Config) -> None:
    """The checks across keys (drones against each other and the geofence); ConfigError if any fails.
    For a configuration built or changed in code (``dataclasses.replace``), as parsing runs them."""
    _cross_checks(cfg)


def parse_trajectory(data: Any, where: str = "trajectory", source: str = "request") -> TrajectoryConfig:
    """A ``trajectory`` table (as in ``[[drones]]``) from any mapping, e.g. an API request."""
    return _trajectory(_Table(data, where, source))


def _cross_checks(cfg: Config) -> None:
    src = cfg.source
    if cfg.station.tick_on_mocap and cfg.mocap.expected_rate_hz != cfg.station.control_rate_hz:
        raise ConfigError(
            f"{src}: station.tick_on_mocap: needs Motive at the control rate "
            f"({cfg.station.control_rate_hz} Hz), but mocap.expected_rate_hz is "
            f"{cfg.mocap.expected_rate_hz} Hz"
        )
    if not cfg.drones:
        raise ConfigError(f"{src}: no drones: add at least one [[drones]] table")
    # imported here: the planner (OSQP, scipy) is not needed to read a configuration
    from groundstation.planning.mpc.obstacle_mpc import MAX_ELLIPSOIDS

    if len(cfg.obstacles) > MAX_ELLIPSOIDS:
        raise ConfigError(f"{src}: obstacles: {len(cfg.obstacles)} ellipsoids, the planner takes at most "
                          f"{MAX_ELLIPSOIDS} (its fixed QP has slots for that many)")
    seen_names: dict[str, int] = {}
    seen_bodies: dict[str | int, str] = {}
    seen_uris: dict[str, str] = {}
    lo, hi = cfg.safety.geofence_lower, cfg.safety.geofence_upper
    for i, d in enumerate(cfg.drones):
        if d.name in seen_names:
            raise ConfigError(f"{src}: drones[{i}].name: {d.name!r} is already drones[{seen_names[d.name]}]")
        seen_names[d.name] = i
        if d.rigid_body in seen_bodies:
            raise ConfigError(
                f"{src}: drones[{i}].rigid_body: drone {d.name!r} uses {d.rigid_body!r}, already "
                f"mapped to drone {seen_bodies[d.rigid_body]!r} (one rigid body per drone)"
            )
        seen_bodies[d.rigid_body] = d.name
        if not d.uri.startswith("sim://"):
            if d.uri in seen_uris:
                raise ConfigError(f"{src}: drones[{i}].uri: {d.uri!r} is already drone {seen_uris[d.uri]!r}")
            seen_uris[d.uri] = d.name
        margin = 0.15
        if not all(lo[k] + margin <= d.start[k] <= hi[k] - margin for k in range(2)):
            raise ConfigError(
                f"{src}: drones[{i}].start: {list(d.start)} is not inside the geofence "
                f"(x, y within {margin} m of [{lo[0]}, {hi[0]}] × [{lo[1]}, {hi[1]}])"
            )
        if not lo[2] - 0.05 <= d.start[2] <= lo[2] + 1.0:
            raise ConfigError(
                f"{src}: drones[{i}].start: z = {d.start[2]} m; a drone starts on the floor or a "
                f"platform at most 1 m above it (geofence floor z = {lo[2]} m)"
            )
        height = d.start[2] + cfg.mission.takeoff_height_m
        if height > hi[2] - margin:
            raise ConfigError(
                f"{src}: mission.takeoff_height_m: {drone_label(d)} would climb to {height:.2f} m, "
                f"above the geofence ceiling {hi[2]} m less {margin} m"
            )
    _check_radios(cfg)
    # a scenario that asks for more drones than the geofence holds
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    if len(cfg.drones) * 0.3**2 > area:
        raise ConfigError(
            f"{src}: {len(cfg.drones)} drones need at least {len(cfg.drones) * 0.09:.1f} m² of "
            f"floor (0.3 m × 0.3 m each); the geofence has {area:.1f} m²"
        )
    _check_missions(cfg)
    starts = [(d.name, d.start) for d in cfg.drones]
    for a in range(len(starts)):
        for b in range(a + 1, len(starts)):
            (na, pa), (nb, pb) = starts[a], starts[b]
            if math.dist(pa[:2], pb[:2]) < 0.3:
                raise ConfigError(
                    f"{src}: drones {na!r} and {nb!r} start {math.dist(pa[:2], pb[:2]):.2f} m "
                    "apart; at least 0.3 m is needed"
                )


def drone_label(d: DroneConfig) -> str:
    return f"drone {d.name!r}"


# ------------------------------------------------------------------------------- drones on radios
@dataclass(frozen=True)
class RadioGroup:
    """One Crazyradio and the drones whose links it carries."""

    key: int | str | None
    """The dongle (index or serial), or None for a drone's radio of its own."""
    profile: RadioProfile
    drones: tuple[int, ...]
    """Indices into ``Config.drones``."""
    label: str
    """``radio 0``, ``radio E7E7E7E7E7``, ``cf1's own radio``."""


def station_link_config(cfg: Config) -> LinkConfig:
    """The link settings the station flies with (groundstation/station/realtime_service.py): its log
    blocks are the downlink the radio budget counts."""
    return LinkConfig(connect_timeout_s=cfg.radio.connect_timeout_s, reconnect=cfg.radio.reconnect)


def link_demand(cfg: Config) -> LinkDemand:
    """The packets per second one drone's link needs as the station flies it: a setpoint per control
    tick, the external pose at its rate, the log blocks, cflib's pings
    (drivers/crazyradio/radio_capacity.py)."""
    return LinkDemand.of(cfg.station.control_rate_hz, cfg.station.extpose_rate_hz,
                         log_block_periods_ms(station_link_config(cfg)))


def radio_profile(cfg: Config, key: int | str | None) -> RadioProfile:
    """The capacity profile of the Crazyradio ``key``: its ``[[radios]]`` table's, else
    ``[radio] protocol``'s."""
    for dongle in cfg.radios:
        if dongle.index == key:
            profile = PROFILES[dongle.protocol or cfg.radio.protocol]
            return profile if dongle.capacity_pps is None else profile.with_capacity(dongle.capacity_pps)
    return PROFILES[cfg.radio.protocol]


def radio_groups(cfg: Config) -> list[RadioGroup]:
    """Every Crazyradio of the configuration with its drones, in the order of their first drone; a
    drone with no radio (``DroneConfig.radio`` None) has one of its own."""
    groups: dict[Any, list[int]] = {}
    for i, d in enumerate(cfg.drones):
        groups.setdefault(("own", i) if d.radio is None else ("radio", d.radio), []).append(i)
    out = []
    for (kind, key), members in groups.items():
        if kind == "own":
            out.append(RadioGroup(None, radio_profile(cfg, None), tuple(members),
                                  f"{cfg.drones[key].name}'s own radio"))
        else:
            out.append(RadioGroup(key, radio_profile(cfg, key), tuple(members), f"radio {key}"))
    return out


def _check_radios(cfg: Config) -> None:
    """Drones that share a Crazyradio are on one channel; no two radio:// drones on one channel and
    address (they would be one Crazyflie); ``[[radios]]`` named once each; every radio's packets
    within its capacity (drivers/crazyradio/radio_capacity.py), else refused with the numbers."""
    src = cfg.source
    seen_dongles: set[int | str] = set()
    for k, dongle in enumerate(cfg.radios):
        if dongle.index in seen_dongles:
            raise ConfigError(f"{src}: radios[{k}].index: Crazyradio {dongle.index!r} has a [[radios]] "
                              "table already")
        seen_dongles.add(dongle.index)
    first_on: dict[int | str, tuple[int, RadioUri]] = {}
    on_air: dict[tuple[int, int], int] = {}
    for i, d in enumerate(cfg.drones):
        if not d.uri.startswith("radio://"):
            continue
        try:
            parsed = parse_radio_uri(d.uri)
        except ValueError as exc:
            raise ConfigError(f"{src}: drones[{i}].uri: {exc}") from None
        if parsed.dongle in first_on:
            j, other = first_on[parsed.dongle]
            if other.channel != parsed.channel:
                raise ConfigError(
                    f"{src}: drones[{i}].uri: {drone_label(d)} ({d.uri}) shares Crazyradio "
                    f"{parsed.dongle} with {drone_label(cfg.drones[j])} ({cfg.drones[j].uri}) on another "
                    f"channel ({parsed.channel}, not {other.channel}): drones that share a Crazyradio must "
                    f"be on one channel (cflib's swarm guide): give it channel {other.channel}, or a "
                    f"Crazyradio of its own")
        else:
            first_on[parsed.dongle] = (i, parsed)
        where = (parsed.channel, parsed.address)
        if where in on_air:
            j = on_air[where]
            raise ConfigError(
                f"{src}: drones[{i}].uri: {drone_label(d)} ({d.uri}) and {drone_label(cfg.drones[j])} "
                f"({cfg.drones[j].uri}) are on channel {parsed.channel} at address "
                f"{parsed.address:010X}: one Crazyflie answers both; give each its own address")
        on_air[where] = i
    demand = link_demand(cfg)
    for group in radio_groups(cfg):
        load = radio_load(group.profile, [demand] * len(group.drones))
        if load.over_capacity:
            names = ", ".join(f"{cfg.drones[i].name} ({cfg.drones[i].uri})" for i in group.drones)
            raise ConfigError(
                f"{src}: {group.label}: {load.describe()}. Drones {names}: each needs "
                f"{demand.packets_per_s:.0f} pk/s ({demand.uplink_pps:.0f} up: setpoints at "
                f"{demand.setpoint_hz:g} Hz, poses at {demand.extpose_hz:g} Hz, pings; "
                f"{demand.downlink_pps:.0f} down: telemetry and pings). Put fewer drones on it (a "
                f"Crazyradio per drone with cflib), or give its [[radios]] table a measured capacity_pps "
                f"or protocol = \"inline\" (Crazyradio 2.0 inline mode; "
                f"drivers/crazyradio/radio_capacity.py has the figures)")


def _check_missions(cfg: Config) -> None:
    """Each drone's mission reference (take-off, trajectory, as the pipeline builds it) and the
    obstacles, through the flight envelope's checks (planning/reference/flight_envelope.py: the same
    ones an API request passes): inside the geofence's walls and ceiling with the drone's size to
    spare, the airborne part above the floor, within the planner's speed and the drone's tilt, the
    goal outside every obstacle; the obstacles inside the fence, apart, and clear of every drone's
    start, take-off point and goal. A mistake in the scenario is an error now, not a failsafe in
    the air."""
    from groundstation.planning.reference.flight_envelope import (
        FlightEnvelope,
        is_speed_or_tilt_problem,
        obstacle_problems,
        reference_problems,
        sample_timeline,
    )
    from groundstation.planning.reference.mission_timeline import build_timeline, trajectory_problem

    env = FlightEnvelope.of(cfg)
    limits = flight_limits(cfg)
    keep_clear: list[tuple[str, tuple[float, float, float]]] = []
    for i, d in enumerate(cfg.drones):
        timeline = build_timeline(d, cfg.mission)
        hover_point = tuple(float(x) for x in timeline(timeline.takeoff_end_s).position)
        samples = sample_timeline(timeline)
        # the path may cross an obstacle (the planner goes round it); its goal may not
        problems = reference_problems(env, samples, timeline.takeoff_end_s, cfg.obstacles)
        # what the planner's bounds and the drone allow, with the figure that fits (planning/
        # trajectory_feasibility.py); the same check as the API's set_trajectory
        problem = trajectory_problem(d.trajectory, limits, hover_point)  # type: ignore[arg-type]
        if problem:
            # it names the figure that fits: the envelope's own speed and tilt lines say less
            problems = [problem] + [p for p in problems if not is_speed_or_tilt_problem(p)]
        if problems:
            raise ConfigError(f"{cfg.source}: drones[{i}].trajectory: {drone_label(d)}: the mission "
                              f"cannot be flown as written: {'; '.join(problems)}")
        hover = hover_point
        keep_clear += [(f"{drone_label(d)}'s start", d.start), (f"{drone_label(d)}'s take-off point", hover)]
    problems = obstacle_problems(env, cfg.obstacles, keep_clear)
    if problems:
        raise ConfigError(f"{cfg.source}: obstacles: {'; '.join(problems)}")


def flight_limits(cfg: Config) -> FlightLimits:
    """The bounds a trajectory must fit (planning/reference/trajectory_feasibility.py) from a configuration:
    the MPC's |u| and velocity bound ``planner.max_speed_mps`` (the pipeline sets both to it), its
    |Δu| bound a_max T_s (MpcConfig's a_max) at ``station.planner_rate_hz``, ``planner.response_lambda``
    (the (6.1) Λ the input reference uses), ``safety.max_tilt_deg`` and the command conversion's
    yaw-rate clamp (90 °/s; the pipeline uses its default)."""
    from groundstation.control.position.command_conversion import DEFAULT_MAX_YAW_RATE_DPS
    from groundstation.planning.mpc.linear_mpc import MpcConfig

    ts = 1.0 / float(cfg.station.planner_rate_hz)
    return FlightLimits(
        max_command_mps=float(cfg.planner.max_speed_mps),
        delta_u_max_mps=MpcConfig().max_accel_mps2 * ts,
        planner_sample_s=ts,
        response_lambda=tuple(float(x) for x in cfg.planner.response_lambda),  # type: ignore[arg-type]
        max_tilt_deg=float(cfg.safety.max_tilt_deg),
        max_yaw_rate_rps=math.radians(DEFAULT_MAX_YAW_RATE_DPS),
    )


def without_unread_keys(data: Mapping[str, Any]) -> dict[str, Any]:
    """TOML-shaped ``data`` with each trajectory's and fault's keys that its kind does not read left
    out: what a flight log recorded before they were refused (they were never flown: the kind did
    not read them), so that its replay parses. Anything malformed is left for the parser to name."""
    out = dict(data)
    drones = out.get("drones")
    if isinstance(drones, list):
        out["drones"] = [_prune(d, "trajectory", TRAJECTORY_KEYS) if isinstance(d, dict) else d
                         for d in drones]
    sim = out.get("sim")
    if isinstance(sim, dict) and isinstance(sim.get("faults"), list):
        keep = {k: ("start_s", "drone", *v) for k, v in FAULT_KEYS.items()}
        out["sim"] = {**sim, "faults": [_only(f, keep) for f in sim["faults"]]}
    return out


def _prune(table: dict, key: str, keys: Mapping[str, tuple[str, ...]]) -> dict:
    inner = table.get(key)
    return {**table, key: _only(inner, keys)} if isinstance(inner, dict) else table


def _only(table: Any, keys: Mapping[str, tuple[str, ...]]) -> Any:
    """``table`` with only ``kind`` and the keys of its kind (as it was where the kind is unknown)."""
    if not isinstance(table, dict) or table.get("kind", "hover") not in keys:
        return table
    own = ("kind", *keys[table.get("kind", "hover")])
    return {k: v for k, v in table.items() if k in own}


def config_to_data(cfg: Config) -> dict[str, Any]:
    """``cfg`` as the TOML-shaped data :func:`parse_config` reads back into an equal configuration
    (the flight log stores it so that a replay flies the recorded configuration). None and
    infinite values are left out: they are the parser's defaults for keys a file does not give."""

    def value(v: Any) -> Any:
        if isinstance(v, Ellipsoid):
            return {"centre": [float(x) for x in v.centre], "half_axes": [float(x) for x in v.half_axes]}
        if dataclasses.is_dataclass(v):
            # a trajectory or a fault: only the keys its kind reads (the parser refuses others)
            own = (("kind", *TRAJECTORY_KEYS[v.kind]) if isinstance(v, TrajectoryConfig) else
                   ("kind", "start_s", "drone", *FAULT_KEYS[v.kind]) if isinstance(v, FaultConfig) else None)
            out = {}
            for f in dataclasses.fields(v):
                x = getattr(v, f.name)
                if x is None or (isinstance(x, float) and math.isinf(x)) or (x == () and f.default == ()):
                    continue
                if own is not None and f.name not in own:
                    continue
                out[f.name] = value(x)
            return out
        if isinstance(v, tuple | list):
            return [value(x) for x in v]
        return v

    data = {}
    for f in dataclasses.fields(cfg):
        if f.name in ("source", "name"):
            continue
        data[f.name] = value(getattr(cfg, f.name))
    return data

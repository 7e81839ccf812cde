"""The TOML configuration (groundstation/config/station_config.py): shipped files load, bad files are refused
with
a message naming the file and the key, and an almost-empty file gets the documented defaults."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest
from repo_paths import REPO_ROOT

from groundstation.config.station_config import (
    Config,
    ConfigError,
    MissionConfig,
    MocapConfig,
    OutputsConfig,
    PlannerConfig,
    RadioConfig,
    SafetyConfig,
    SimConfig,
    StationConfig,
    TrajectoryConfig,
    load_config,
    parse_config,
)

ROOT = REPO_ROOT
SHIPPED = sorted([ROOT / "configs" / "sim.toml", ROOT / "configs" / "lab.example.toml",
                  *(ROOT / "configs" / "scenarios").glob("*.toml")])

ONE_DRONE = '[[drones]]\nname = "cf1"\nuri = "udp://127.0.0.1:19850"\n'


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def refused(tmp_path: Path, text: str, *needles: str) -> str:
    """Load ``text`` from a file; it must raise ConfigError naming the file and every needle."""
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message, message
    for needle in needles:
        assert needle in message, f"{needle!r} not in {message!r}"
    return message


def drone(name: str, start: tuple[float, float, float] = (0.0, 0.0, 0.0), **extra: str) -> str:
    lines = [
        "[[drones]]",
        f'name = "{name}"',
        'uri = "sim://"',
        f"start = [{start[0]}, {start[1]}, {start[2]}]",
    ]
    lines += [f"{k} = {v}" for k, v in extra.items()]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ shipped files
def test_the_shipped_file_list_is_not_empty():
    names = {p.name for p in SHIPPED}
    assert {"sim.toml", "obstacle.toml", "swap4.toml", "hover.toml"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_shipped_config_loads(path: Path):
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    assert cfg.source == str(path)
    assert cfg.name == path.stem
    assert len(cfg.drones) >= 1
    lo, hi = cfg.safety.geofence_lower, cfg.safety.geofence_upper
    for d in cfg.drones:
        assert cfg.drone(d.name) is d
        assert all(lo[k] <= d.start[k] <= hi[k] for k in range(3))


def test_obstacle_scenario():
    cfg = load_config(ROOT / "configs" / "scenarios" / "obstacle.toml")
    assert [d.name for d in cfg.drones] == ["cf1"]
    assert len(cfg.obstacles) == 1
    np.testing.assert_allclose(cfg.obstacles[0].centre, [2.0, 2.0, 2.0])
    np.testing.assert_allclose(cfg.obstacles[0].half_axes, [0.368, 0.368, 0.46])
    assert cfg.planner.estimate_lambda is True
    assert cfg.planner.response_lambda == (0.5, 0.5, 0.5)
    assert cfg.planner.initial_lambda == (1.0, 1.0, 1.0)
    assert cfg.drones[0].trajectory.kind == "hover"
    assert cfg.drones[0].trajectory.position == (3.0, 3.0, 3.0)
    assert cfg.safety.geofence_upper == (3.6, 3.6, 3.7)
    assert cfg.mission.transfer_speed_mps == 0.8


def test_swap4_scenario():
    cfg = load_config(ROOT / "configs" / "scenarios" / "swap4.toml")
    assert [d.name for d in cfg.drones] == ["cf1", "cf2", "cf3", "cf4"]
    assert [d.uri for d in cfg.drones] == [f"udp://127.0.0.1:{p}" for p in range(19850, 19854)]
    # rigid bodies default to the drone's name
    assert [d.rigid_body for d in cfg.drones] == ["cf1", "cf2", "cf3", "cf4"]
    assert len(cfg.obstacles) == 1
    np.testing.assert_allclose(cfg.obstacles[0].centre, [0.0, 0.0, 1.0])
    # each drone flies to the start of the one opposite it
    for d in cfg.drones:
        target = d.trajectory.position
        assert target is not None
        np.testing.assert_allclose(target[:2], [-d.start[0], -d.start[1]])


def test_robustness_scenario_has_its_payload_and_battery_sag():
    cfg = load_config(ROOT / "configs" / "scenarios" / "robustness.toml")
    assert cfg.drones[0].payload_grams == 6.0
    (fault,) = cfg.sim.faults
    assert fault.kind == "battery_sag"
    assert fault.start_s == 12.0 and fault.value == 3.1
    assert fault.duration_s == math.inf and fault.drone is None
    assert fault.value < cfg.safety.low_battery_v  # the point of the scenario: it must land


def test_sim_toml_documents_the_defaults():
    """configs/sim.toml says its values are the defaults: it must agree with an almost-empty file."""
    annotated = load_config(ROOT / "configs" / "sim.toml")
    bare = parse_config({"drones": [{"name": "cf1", "uri": "sim://"}]})
    for section in ("station", "mocap", "radio", "safety", "mission", "planner", "outputs", "sim"):
        assert getattr(annotated, section) == getattr(bare, section), section


# ------------------------------------------------------------------------------ defaults
def test_an_almost_empty_config_gets_the_documented_defaults(tmp_path: Path):
    cfg = load_config(write(tmp_path, ONE_DRONE, "tiny.toml"))
    assert cfg.name == "tiny"
    assert cfg.station.control_rate_hz == 100.0
    assert cfg.station.planner_rate_hz == 10.0
    assert cfg.station.extpose_rate_hz == 50.0
    assert cfg.safety.geofence_lower == (-2.0, -2.0, 0.0)
    assert cfg.safety.geofence_upper == (2.0, 2.0, 2.5)
    assert cfg.safety.mocap_timeout_s == 0.25
    assert cfg.safety.low_battery_v == 3.2 and cfg.safety.ready_battery_v == 3.6
    assert cfg.safety.landed_zero_thrust_s == 2.5
    assert cfg.mission.takeoff_height_m == 1.0
    assert cfg.mission.autostart is True
    assert cfg.planner.response_lambda == (1.0, 1.0, 1.0)
    assert cfg.planner.initial_lambda is None
    assert cfg.planner.estimate_lambda is False
    assert cfg.mocap.up_axis == "z" and cfg.mocap.command_port == 1510 and cfg.mocap.version is None
    assert cfg.outputs.rerun == "save" and cfg.outputs.summary_json is None
    assert cfg.sim.faults == () and cfg.sim.seed == 1
    assert cfg.obstacles == ()
    (d,) = cfg.drones
    assert d.name == "cf1" and d.uri == "udp://127.0.0.1:19850"
    assert d.rigid_body == "cf1"
    assert d.start == (0.0, 0.0, 0.0)
    assert d.estimator == "kf"
    assert d.payload_grams == 0.0
    assert d.firmware == "release"
    assert cfg.radio.connect_timeout_s == 30.0 and cfg.radio.reconnect is True
    assert d.trajectory == TrajectoryConfig()
    assert d.trajectory.kind == "hover" and d.trajectory.position is None


def test_parser_defaults_equal_the_dataclass_defaults():
    """The parser repeats every default: it must not drift from the dataclasses'."""
    cfg = parse_config({"drones": [{"name": "cf1", "uri": "sim://"}]})
    assert cfg.station == StationConfig()
    assert cfg.mocap == MocapConfig()
    assert cfg.safety == SafetyConfig()
    assert cfg.mission == MissionConfig()
    assert cfg.planner == PlannerConfig()
    assert cfg.outputs == OutputsConfig()
    assert cfg.sim == SimConfig()
    assert cfg.radio == RadioConfig()


def test_values_given_override_the_defaults(tmp_path: Path):
    text = (
        "[station]\ncontrol_rate_hz = 200\nplanner_rate_hz = 20\n"
        "[mission]\nautostart = false\ntakeoff_height_m = 0.5\n"
        + ONE_DRONE
        + 'rigid_body = 7\ntrajectory = { kind = "waypoints", points = [[0, 0, 1], [1, 0, 1]] }\n'
    )
    cfg = load_config(write(tmp_path, text, "ok.toml"))
    assert cfg.station.control_rate_hz == 200.0 and cfg.station.planner_rate_hz == 20.0
    assert cfg.mission.autostart is False and cfg.mission.takeoff_height_m == 0.5
    assert cfg.drones[0].rigid_body == 7
    assert cfg.drones[0].trajectory.points == ((0.0, 0.0, 1.0), (1.0, 0.0, 1.0))


# ------------------------------------------------------------------------------ refused inputs
def test_radio_firmware_and_natnet_42_keys(tmp_path: Path):
    text = ('[radio]\nconnect_timeout_s = 8.0\nreconnect = false\n[mocap]\nversion = "4.2"\n'
            + ONE_DRONE + 'firmware = "uncompensated"\n')
    cfg = load_config(write(tmp_path, text))
    assert cfg.radio.connect_timeout_s == 8.0 and cfg.radio.reconnect is False
    assert cfg.mocap.version == "4.2" and cfg.drones[0].firmware == "uncompensated"
    refused(tmp_path, ONE_DRONE + 'firmware = "custom"\n', "drones[0].firmware", "release", "uncompensated")
    refused(tmp_path, "[radio]\nconnect_timeout_s = 0.1\n" + ONE_DRONE, "radio.connect_timeout_s")
    refused(tmp_path, '[mocap]\nversion = "5.0"\n' + ONE_DRONE, "mocap.version", "4.2", "'5.0'")
    kalman = load_config(write(tmp_path, '[sim]\nonboard_estimator = "kalman"\n' + ONE_DRONE))
    assert kalman.sim.onboard_estimator == "kalman"
    refused(tmp_path, '[sim]\nonboard_estimator = "ekf"\n' + ONE_DRONE, "sim.onboard_estimator", "kalman")


def test_unknown_top_level_key(tmp_path: Path):
    message = refused(tmp_path, ONE_DRONE + "[statoin]\ncontrol_rate_hz = 100\n", "unknown key", "statoin")
    assert "station." not in message


def test_unknown_nested_key_is_named_with_its_path(tmp_path: Path):
    refused(tmp_path, ONE_DRONE + "colour = 1\n", "unknown key", "drones[0].colour")


def test_unknown_keys_in_a_section_and_a_trajectory(tmp_path: Path):
    refused(tmp_path, "[safety]\nmocap_timeout = 0.3\n" + ONE_DRONE, "safety.mocap_timeout")
    refused(
        tmp_path,
        ONE_DRONE + 'trajectory = { kind = "helix", radius = 0.2 }\n',
        "drones[0].trajectory.radius",
    )


def test_wrong_type(tmp_path: Path):
    refused(
        tmp_path,
        '[station]\ncontrol_rate_hz = "fast"\n' + ONE_DRONE,
        "station.control_rate_hz",
        "expected a finite number",
        "'fast'",
    )


def test_a_boolean_is_not_a_number(tmp_path: Path):
    refused(tmp_path, "[safety]\nhold_s = true\n" + ONE_DRONE, "safety.hold_s", "expected a finite number")


def test_out_of_range(tmp_path: Path):
    refused(tmp_path, "[safety]\nmocap_timeout_s = -1\n" + ONE_DRONE, "safety.mocap_timeout_s", "-1")


def test_planner_rate_must_divide_the_control_rate(tmp_path: Path):
    refused(
        tmp_path,
        "[station]\ncontrol_rate_hz = 100\nplanner_rate_hz = 30\n" + ONE_DRONE,
        "station.planner_rate_hz",
        "must divide the control rate",
    )


def test_planner_rate_above_the_control_rate_is_refused(tmp_path: Path):
    refused(
        tmp_path,
        "[station]\ncontrol_rate_hz = 20\nplanner_rate_hz = 40\n" + ONE_DRONE,
        "station.planner_rate_hz",
    )


def test_two_drones_on_one_rigid_body(tmp_path: Path):
    text = drone("alpha", rigid_body='"body"') + drone("bravo", (1.0, 0.0, 0.0), rigid_body='"body"')
    refused(tmp_path, text, "drones[1].rigid_body", "'body'", "'alpha'")


def test_a_drone_named_like_another_drones_rigid_body(tmp_path: Path):
    # the first drone's rigid body defaults to its name
    text = drone("cf2") + drone("cf9", (1.0, 0.0, 0.0), rigid_body='"cf2"')
    refused(tmp_path, text, "drones[1].rigid_body", "'cf2'")


def test_duplicate_drone_names(tmp_path: Path):
    text = drone("cf1") + drone("cf1", (1.0, 0.0, 0.0))
    refused(tmp_path, text, "drones[1].name", "'cf1'", "drones[0]")


def test_two_drones_on_one_radio_uri(tmp_path: Path):
    text = (
        '[[drones]]\nname = "a"\nuri = "radio://0/80/2M/E7E7E7E701"\n'
        '[[drones]]\nname = "b"\nuri = "radio://0/80/2M/E7E7E7E701"\nstart = [1, 0, 0]\n'
    )
    refused(tmp_path, text, "drones[1].uri", "'a'")


@pytest.mark.parametrize("uri", ["http://127.0.0.1", "E7E7E7E701", ""])
def test_bad_uri(tmp_path: Path, uri: str):
    refused(tmp_path, f'[[drones]]\nname = "cf1"\nuri = "{uri}"\n', "drones[0].uri", "expected a cflib URI")


@pytest.mark.parametrize("uri", ["udp://127.0.0.1:99999", "udp://nohost", "udp://", "udp://127.0.0.1:0"])
def test_a_udp_uri_cflib_cannot_open_is_refused_naming_it(tmp_path: Path, uri: str):
    refused(tmp_path, f'[[drones]]\nname = "cf1"\nuri = "{uri}"\n', "drones[0].uri",
            "expected udp://HOST:PORT with a port in 1..65535", repr(uri))


@pytest.mark.parametrize("name", ["", "cf 1", "cf.1"])
def test_bad_drone_name(tmp_path: Path, name: str):
    refused(tmp_path, f'[[drones]]\nname = "{name}"\nuri = "sim://"\n', "drones[0].name")


def test_missing_uri(tmp_path: Path):
    refused(tmp_path, '[[drones]]\nname = "cf1"\n', "drones[0].uri", "is required")


@pytest.mark.parametrize("start", [(2.5, 0.0, 0.0), (0.0, -1.9, 0.0)])
def test_start_outside_the_geofence(tmp_path: Path, start: tuple[float, float, float]):
    refused(tmp_path, drone("cf1", start), "drones[0].start", "not inside the geofence")


def test_takeoff_height_above_the_ceiling(tmp_path: Path):
    message = refused(
        tmp_path,
        "[mission]\ntakeoff_height_m = 2.4\n" + drone("cf1"),
        "mission.takeoff_height_m",
        "'cf1'",
        "ceiling",
    )
    assert "2.40 m" in message


def test_takeoff_height_counts_from_the_start(tmp_path: Path):
    # 1 m take-off from a 0.9 m platform would reach 1.9 m, above a 2 m ceiling less its 0.15 m margin
    low_ceiling = "[safety]\ngeofence_upper = [2.0, 2.0, 2.0]\n"
    refused(tmp_path, low_ceiling + drone("cf1", (0.0, 0.0, 0.9)), "mission.takeoff_height_m", "1.90 m")


def test_a_start_below_the_floor_or_high_above_it_is_refused(tmp_path: Path):
    refused(tmp_path, drone("cf1", (0.0, 0.0, -1.0)), "drones[0].start", "z = -1.0 m")
    refused(tmp_path, drone("cf1", (0.0, 0.0, 1.5)), "drones[0].start", "z = 1.5 m")


def test_more_drones_than_the_floor_holds(tmp_path: Path):
    # 0.6 m x 0.6 m = 0.36 m² has no room for five 0.3 m x 0.3 m footprints (0.45 m²)
    fence = "[safety]\ngeofence_lower = [-0.3, -0.3, 0.0]\ngeofence_upper = [0.3, 0.3, 2.5]\n"
    five = fence + "".join(drone(f"d{i}") for i in range(5))
    refused(tmp_path, five, "5 drones", "floor", "0.3 m × 0.3 m")


def test_two_drones_starting_too_close(tmp_path: Path):
    text = drone("cf1", (0.0, 0.0, 0.0)) + drone("cf2", (0.1, 0.0, 0.0))
    refused(tmp_path, text, "'cf1'", "'cf2'", "0.10 m apart")


def test_two_drones_0_3_m_apart_are_accepted(tmp_path: Path):
    cfg = load_config(write(tmp_path, drone("cf1") + drone("cf2", (0.0, 0.3, 0.0)), "ok.toml"))
    assert [d.name for d in cfg.drones] == ["cf1", "cf2"]


def test_a_fault_naming_an_unknown_drone(tmp_path: Path):
    text = ONE_DRONE + '[[sim.faults]]\nkind = "mocap_dropout"\nstart_s = 1.0\ndrone = "cf9"\n'
    refused(tmp_path, text, "sim.faults[0].drone", "'cf9'", "cf1")


def test_an_unknown_fault_kind(tmp_path: Path):
    refused(tmp_path, ONE_DRONE + '[[sim.faults]]\nkind = "lightning"\n', "sim.faults[0].kind", "'lightning'")


@pytest.mark.parametrize("value", ["0.0", "1.0", "1.5"])
def test_packet_loss_must_be_a_ratio_in_the_open_interval(tmp_path: Path, value: str):
    text = ONE_DRONE + f'[[sim.faults]]\nkind = "packet_loss"\nstart_s = 1.0\nvalue = {value}\n'
    refused(tmp_path, text, "sim.faults[0].value", "packet_loss")


def test_packet_loss_inside_the_interval_is_accepted(tmp_path: Path):
    text = ONE_DRONE + '[[sim.faults]]\nkind = "packet_loss"\nstart_s = 1.0\nduration_s = 2.0\nvalue = 0.3\n'
    (fault,) = load_config(write(tmp_path, text, "ok.toml")).sim.faults
    assert (fault.kind, fault.start_s, fault.duration_s, fault.value) == ("packet_loss", 1.0, 2.0, 0.3)


def test_invalid_toml_syntax(tmp_path: Path):
    refused(tmp_path, ONE_DRONE + "[station\ncontrol_rate_hz = 100\n", "not valid TOML")


def test_a_missing_file_names_the_path(tmp_path: Path):
    path = tmp_path / "nowhere" / "missing.toml"
    with pytest.raises(ConfigError, match=re.escape(str(path))) as info:
        load_config(path)
    assert "cannot read" in str(info.value)


def test_no_drones_at_all(tmp_path: Path):
    refused(tmp_path, "[station]\ncontrol_rate_hz = 100\n", "no drones", "[[drones]]")


def test_an_empty_file_has_no_drones(tmp_path: Path):
    refused(tmp_path, "", "no drones")


@pytest.mark.parametrize(
    "upper",
    ["[2.0, 2.0, 0.0]", "[-2.0, 2.0, 2.5]", "[2.0, -1.7, 2.5]"],
    ids=["z-equal", "x-equal", "y-too-small"],
)
def test_geofence_upper_must_exceed_lower(tmp_path: Path, upper: str):
    text = f"[safety]\ngeofence_lower = [-2.0, -2.0, 0.0]\ngeofence_upper = {upper}\n" + ONE_DRONE
    refused(tmp_path, text, "safety.geofence_upper", "geofence_lower")


def test_geofence_corner_must_be_three_numbers(tmp_path: Path):
    refused(tmp_path, "[safety]\ngeofence_lower = [0, 0]\n" + ONE_DRONE, "safety.geofence_lower", "three")


def test_ready_battery_below_the_landing_threshold(tmp_path: Path):
    text = "[safety]\nlow_battery_v = 3.5\nready_battery_v = 3.4\n" + ONE_DRONE
    refused(tmp_path, text, "safety.ready_battery_v", "low_battery_v")


def test_a_non_positive_obstacle_axis(tmp_path: Path):
    text = ONE_DRONE + "[[obstacles]]\ncentre = [1, 1, 1]\nhalf_axes = [0.3, 0.0, 0.3]\n"
    refused(tmp_path, text, "obstacles[0].half_axes")


def test_waypoints_need_points(tmp_path: Path):
    refused(tmp_path, ONE_DRONE + 'trajectory = { kind = "waypoints" }\n', "drones[0].trajectory.points")


def test_a_bad_waypoint_is_named_by_its_index(tmp_path: Path):
    text = ONE_DRONE + 'trajectory = { kind = "waypoints", points = [[0, 0, 1], [1, 1]] }\n'
    refused(tmp_path, text, "drones[0].trajectory.points[1]")


def test_a_section_that_is_not_a_table(tmp_path: Path):
    refused(tmp_path, "station = 5\n" + ONE_DRONE, "station", "expected a table")


def test_parse_config_names_its_source():
    with pytest.raises(ConfigError, match=r"^lab\.toml: station\.control_rate_hz"):
        data = {"station": {"control_rate_hz": 5}, "drones": [{"name": "a", "uri": "sim://"}]}
        parse_config(data, "lab.toml")


# ------------------------------------------------------------------------------ found in review (fixed)
def test_a_file_that_is_not_utf8_is_a_config_error(tmp_path: Path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(ONE_DRONE.encode() + "# höhe\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=re.escape(str(path))):
        load_config(path)


def test_an_integer_too_large_for_a_float_is_a_config_error(tmp_path: Path):
    text = "[station]\ncontrol_rate_hz = " + "9" * 400 + "\n" + ONE_DRONE
    refused(tmp_path, text, "station.control_rate_hz")


def test_tick_on_mocap_needs_motive_at_the_control_rate(tmp_path: Path):
    text = "[station]\ntick_on_mocap = true\n[mocap]\nexpected_rate_hz = 120.0\n" + ONE_DRONE
    refused(tmp_path, text, "station.tick_on_mocap", "120.0 Hz")
    ok = "[station]\ntick_on_mocap = true\n[mocap]\nexpected_rate_hz = 100.0\n" + ONE_DRONE
    path = tmp_path / "ok.toml"
    path.write_text(ok)
    assert load_config(path).station.tick_on_mocap is True


def test_more_obstacles_than_the_planner_takes_are_refused(tmp_path: Path):
    one = "[[obstacles]]\ncentre = [{k}.0, 1.0, 1.0]\nhalf_axes = [0.1, 0.1, 0.1]\n"
    five = "".join(one.format(k=k) for k in range(5))
    refused(tmp_path, five + ONE_DRONE, "obstacles", "at most 4")


# ------------------------------------------------------------------------------ the mission itself


def test_a_trajectory_that_leaves_the_geofence_is_refused_before_anything_flies(tmp_path: Path):
    text = drone("cf1", trajectory='{ kind = "hover", position = [2.5, 0.0, 1.0], duration_s = 2.0 }')
    refused(tmp_path, text, "drones[0].trajectory", "'cf1'", "goal", "beyond the ")


def test_a_goal_inside_an_obstacle_is_refused_but_a_path_through_one_is_not(tmp_path: Path):
    obstacle = "[[obstacles]]\ncentre = [1.0, 0.0, 1.0]\nhalf_axes = [0.3, 0.3, 0.4]\n"
    inside = drone("cf1", trajectory='{ kind = "hover", position = [1.0, 0.0, 1.0], duration_s = 2.0 }')
    refused(tmp_path, inside + obstacle, "drones[0].trajectory", "inside obstacle 0")
    # the straight line to (1.8, 0, 1) crosses the ellipsoid: the planner's job, not an error
    through = drone("cf1", trajectory='{ kind = "hover", position = [1.8, 0.0, 1.0], duration_s = 2.0 }')
    cfg = load_config(write(tmp_path, through + obstacle, "ok.toml"))
    assert cfg.drones[0].trajectory.position == (1.8, 0.0, 1.0)


def test_drones_copies_whose_shifted_trajectory_leaves_the_geofence_say_why(tmp_path: Path):
    from groundstation.config.shipped_configs import with_drone_count

    cfg = load_config(ROOT / "configs" / "scenarios" / "swap4.toml")
    with pytest.raises(ConfigError, match=r"beyond the .*\(--drones 1 flies copies of the first drone"):
        with_drone_count(cfg, 1)


# ------------------------------------------------------------------------------ wrong types anywhere
_WRONG_VALUES = ([], ["cf1"], {}, {"a": 1}, "", "x", True, 10**400, -1, 1e308, float("nan"), None)


def _leaves(node, path=()):
    """Every (path, value) of a TOML-shaped tree, lists and tables included."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield (*path, k), v
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield (*path, i), v
            yield from _leaves(v, (*path, i))


def _replaced(node, path, value):
    import copy

    out = copy.deepcopy(node)
    target = out
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return out


def test_a_wrong_type_at_any_key_is_a_config_error_never_a_traceback():
    """Every key of a full configuration (drones, obstacles, faults, outputs, api) replaced by each of
    a dozen wrong values: the parser refuses each with ConfigError naming where, or accepts it; it
    never raises anything else (``[[sim.faults]] drone = ["cf1"]`` used to be a TypeError)."""
    import tomllib

    data = tomllib.loads((ROOT / "configs" / "sim.toml").read_text())
    data["obstacles"] = [{"centre": [1.0, 1.0, 1.0], "half_axes": [0.2, 0.2, 0.3]}]
    data.setdefault("sim", {})["faults"] = [
        {"kind": "wind", "start_s": 5.0, "duration_s": 1.0, "drone": data["drones"][0]["name"],
         "vector": [0.0, 0.01, 0.0]}]
    data["api"] = {"enabled": False, "keys_dir": "keys"}
    parse_config(data, "<base>")                       # the base configuration is valid
    cases = refused = 0
    for path, _ in _leaves(data):
        for value in _WRONG_VALUES:
            cases += 1
            try:
                parse_config(_replaced(data, path, value), "<fuzz>")
            except ConfigError:
                refused += 1
    assert cases > 500 and refused > cases // 2, (cases, refused)


def test_a_fault_for_a_list_of_drones_is_refused_by_name(tmp_path):
    text = drone("cf1") + '[[sim.faults]]\nkind = "land"\nstart_s = 5.0\ndrone = ["cf1"]\n'
    refused(tmp_path, text, "sim.faults[0].drone: expected one drone's name", "['cf1']")


def test_the_mocap_interface_must_be_an_address_that_can_reach_the_server(tmp_path):
    refused(tmp_path, ONE_DRONE + '[mocap]\ninterface = "eth0"\n', "mocap.interface", "IPv4 address")
    refused(tmp_path, ONE_DRONE + '[mocap]\nserver = "192.168.1.10"\n', "mocap.interface",
            "127.0.0.1 (loopback) cannot reach the Motive server 192.168.1.10")
    ok = load_config(write(tmp_path, ONE_DRONE + '[mocap]\nserver = "192.168.1.10"\ninterface = "0.0.0.0"\n'
                           'accept_only_server = false\n', "ok.toml"))
    assert ok.mocap.interface == "0.0.0.0" and ok.mocap.accept_only_server is False
    assert load_config(write(tmp_path, ONE_DRONE, "d.toml")).mocap.accept_only_server is True


def test_the_natnet_versions_accepted_are_the_ones_the_client_decodes():
    """mocap.version, the command line's --version choices and the client's set must not drift."""
    from groundstation.cli.main import NATNET_VERSIONS
    from groundstation.config.station_config import MOCAP_VERSIONS
    from groundstation.drivers.optitrack_natnet.client import SUPPORTED_STREAM_VERSIONS

    assert tuple(MOCAP_VERSIONS) == tuple(NATNET_VERSIONS) == tuple(SUPPORTED_STREAM_VERSIONS)


def test_a_key_the_trajectory_kind_or_the_fault_does_not_read_is_an_error(tmp_path: Path):
    """A figure-eight given ``radius_m`` flew its default size, and a ``wind`` given ``value`` flew
    with no force: a key the kind does not read is refused, naming the keys it does."""
    refused(tmp_path, ONE_DRONE + 'trajectory = { kind = "figure8", radius_m = 0.3 }\n',
            "drones[0].trajectory.radius_m", "not a key of a 'figure8' trajectory", "half_length_m")
    refused(tmp_path, ONE_DRONE + 'trajectory = { kind = "hover", centre = [0.0, 0.0, 1.0] }\n',
            "trajectory.centre", "'hover'", "position")
    refused(tmp_path, ONE_DRONE + '[[sim.faults]]\nkind = "wind"\nstart_s = 1.0\nvalue = 0.1\n',
            "sim.faults[0].value", "not a key of a 'wind' fault", "vector")
    refused(tmp_path, ONE_DRONE + '[[sim.faults]]\nkind = "wind"\nstart_s = 1.0\n',
            "sim.faults[0].vector", "non-zero")
    refused(tmp_path, ONE_DRONE + '[[sim.faults]]\nkind = "land"\nstart_s = 1.0\nduration_s = 2.0\n',
            "sim.faults[0].duration_s", "'land' fault")
    fault = '[[sim.faults]]\nkind = "mocap_dropout"\nstart_s = 1.0\nvector = [1, 0, 0]\n'
    refused(tmp_path, ONE_DRONE + fault, "sim.faults[0].vector", "'mocap_dropout' fault")
    text = (ONE_DRONE + 'trajectory = { kind = "figure8", half_length_m = 0.5 }\n'
            '[[sim.faults]]\nkind = "wind"\nstart_s = 1.0\nvector = [0.05, 0.0, 0.0]\n')
    ok = load_config(write(tmp_path, text))
    assert ok.drones[0].trajectory.half_length_m == 0.5 and ok.sim.faults[0].vector == (0.05, 0.0, 0.0)


def test_a_configuration_recorded_with_every_key_still_parses_for_replay():
    """Flight logs written before kinds refused foreign keys hold every trajectory and fault key
    (config_to_data wrote all of them): replay leaves out the ones the kind never read."""
    from groundstation.config.station_config import config_to_data, without_unread_keys

    old = {"drones": [{"name": "cf1", "uri": "sim://", "trajectory": {
               "kind": "hover", "centre": [0.0, 0.0, 1.0], "radius_m": 0.5, "duration_s": 4.0}}],
           "sim": {"faults": [{"kind": "land", "start_s": 3.0, "value": 0.0, "vector": [0, 0, 0]}]}}
    with pytest.raises(ConfigError, match="not a key of a 'hover' trajectory"):
        parse_config(old)
    cfg = parse_config(without_unread_keys(old))
    assert cfg.drones[0].trajectory.duration_s == 4.0 and cfg.sim.faults[0].kind == "land"
    assert parse_config(config_to_data(cfg)) == dataclasses.replace(cfg, source="<config>")


def test_yaw_references_and_the_start_heading_are_checked_at_the_edge(tmp_path: Path):
    """Issue 19: a NaN or out-of-range yaw is refused, naming the key; ``along_path`` refuses a
    constant yaw_deg beside it and a hover (no path to face); the start heading and the ESEKF parse."""
    refused(tmp_path, ONE_DRONE + 'trajectory = { kind = "helix", yaw_deg = nan }\n',
            "drones[0].trajectory.yaw_deg", "finite number")
    refused(tmp_path, ONE_DRONE + 'trajectory = { kind = "helix", yaw_deg = 270.0 }\n',
            "drones[0].trajectory.yaw_deg", "<= 180")
    refused(tmp_path, ONE_DRONE + 'trajectory = { kind = "helix", yaw_mode = "spin" }\n',
            "drones[0].trajectory.yaw_mode", "along_path")
    both = 'trajectory = { kind = "helix", yaw_mode = "along_path", yaw_deg = 10.0 }\n'
    refused(tmp_path, ONE_DRONE + both,
            "drones[0].trajectory.yaw_deg", "one or the other")
    refused(tmp_path, ONE_DRONE + 'trajectory = { kind = "hover", yaw_mode = "along_path" }\n',
            "drones[0].trajectory.yaw_mode", "no path")
    refused(tmp_path, ONE_DRONE + "start_yaw_deg = -181.0\n", "drones[0].start_yaw_deg", ">= -180")
    refused(tmp_path, ONE_DRONE + 'estimator = "ukf"\n', "drones[0].estimator", "esekf")
    eight = 'kind = "figure8", half_length_m = 0.5, period_s = 20.0, yaw_mode = "along_path"'
    text = ONE_DRONE + f'start_yaw_deg = -135.0\nestimator = "esekf"\ntrajectory = {{ {eight} }}\n'
    cfg = load_config(write(tmp_path, text))
    d = cfg.drones[0]
    assert (d.start_yaw_deg, d.estimator, d.trajectory.yaw_mode, d.trajectory.yaw_deg) == \
        (-135.0, "esekf", "along_path", None)
    from groundstation.config.station_config import config_to_data
    assert parse_config(config_to_data(cfg)).drones == cfg.drones


def test_a_trajectory_faster_than_the_planner_allows_is_refused_with_what_fits(tmp_path: Path):
    """Issue 19 item 2: the helix r 0.5 m at 0.4 Hz needs 1.26 m/s where the planner allows 1.0, and
    the input (6.1) needs to follow it (u = V + Λ⁻¹ V̇) is larger still: refused, naming the
    frequency that fits, never flown smaller; that frequency is accepted."""
    import re as _re

    fast = 'trajectory = { kind = "helix", radius_m = 0.5, frequency_hz = 0.4 }\n'
    message = refused(tmp_path, ONE_DRONE + fast, "drones[0].trajectory", "needs 1.26 m/s",
                      "planner.max_speed_mps", "at most")
    fits = float(_re.search(r"at most ([0-9.]+) Hz", message).group(1))
    assert 0.1 < fits < 0.4
    ok = load_config(write(tmp_path, ONE_DRONE + fast.replace("0.4 }", f"{fits} }}"), "ok.toml"))
    assert ok.drones[0].trajectory.frequency_hz == fits


# ------------------------------------------------------------------------------ drones on radios
def _on_radio(name: str, uri: str, start: tuple[float, float], **extra: str) -> str:
    lines = ["[[drones]]", f'name = "{name}"', f'uri = "{uri}"', f"start = [{start[0]}, {start[1]}, 0.0]"]
    return "\n".join(lines + [f"{k} = {v}" for k, v in extra.items()]) + "\n"


def test_drones_that_share_a_crazyradio_on_two_channels_are_refused_naming_both(tmp_path: Path):
    """Issue 21: cflib serialises the links of one dongle, which must be on one channel."""
    text = (_on_radio("cf1", "radio://0/80/2M/E7E7E7E701", (-0.5, 0.5))
            + _on_radio("cf2", "radio://0/83/2M/E7E7E7E702", (0.5, -0.5)))
    refused(tmp_path, text, "drones[1].uri", "radio://0/83/2M/E7E7E7E702", "radio://0/80/2M/E7E7E7E701",
            "one channel", "channel 80")
    # on their own dongles they may differ (the lab template)
    ok = load_config(write(tmp_path, text.replace("radio://0/83", "radio://1/83")))
    assert [d.radio for d in ok.drones] == [0, 1]


def test_two_uris_that_reach_one_crazyflie_are_refused(tmp_path: Path):
    """The same channel and address on two dongles (or in another spelling) is one Crazyflie twice."""
    text = (_on_radio("cf1", "radio://0/80/2M/E7E7E7E701", (-0.5, 0.5))
            + _on_radio("cf2", "radio://1/80/2M/e7e7e7e701", (0.5, -0.5)))
    refused(tmp_path, text, "drones[1].uri", "one Crazyflie answers both", "E7E7E7E701")


@pytest.mark.parametrize(("uri", "needle"), [
    ("radio://0/80/3M/E7E7E7E701", "data rate '3M'"),
    ("radio://0/126/2M/E7E7E7E701", "channel '126'"),
    ("radio://0/80/2M/E7E7E7E701-1", "address 'E7E7E7E701-1'"),
    ("radio://0/80/2M/E7E7E7E701?rate=5", "rate_limit"),
    ("radio://0/80/2M/E7/extra", "4 parts"),
])
def test_a_radio_uri_that_cflib_would_misread_is_refused(tmp_path: Path, uri: str, needle: str):
    """cflib takes an unknown data rate for 2M and raises on a bad address in its own thread."""
    refused(tmp_path, _on_radio("cf1", uri, (0.5, 0.5)), "drones[0].uri", needle)


def test_a_radio_over_its_capacity_is_refused_with_the_numbers(tmp_path: Path):
    """Issue 21: two drones of this station need 2 × 160 packets/s; two links on one dongle with
    cflib's legacy protocol carry about 200 (crazyradio2-firmware PR #25): refused, with the numbers
    and the way out. In Crazyradio 2.0 inline mode (1370 pk/s) or at a measured capacity they fit."""
    text = (_on_radio("cf1", "radio://0/80/2M/E7E7E7E701", (-0.5, 0.5))
            + _on_radio("cf2", "radio://0/80/2M/E7E7E7E702", (0.5, -0.5)))
    message = refused(tmp_path, text, "radio 0", "2 drones × 160 pk/s = 320 pk/s of its 200 pk/s",
                      "legacy protocol", "160 %", "setpoints at 62 Hz", "cf1 (radio://0/80/2M/E7E7E7E701)")
    assert "[[radios]]" in message
    inline = load_config(write(tmp_path, '[radio]\nprotocol = "inline"\n' + text))
    assert inline.radio.protocol == "inline" and [d.radio for d in inline.drones] == [0, 0]
    measured = load_config(write(tmp_path, text + "[[radios]]\nindex = 0\ncapacity_pps = 500\n"))
    assert measured.radios[0].capacity_pps == 500.0
    # the same check for a configuration built in code
    from groundstation.config.station_config import validate
    with pytest.raises(ConfigError, match="of its 200 pk/s"):
        validate(dataclasses.replace(measured, radios=()))


def test_simulated_drones_name_the_radio_they_share(tmp_path: Path):
    """A udp:// or sim:// drone's ``radio`` puts it on a simulated Crazyradio; a radio:// drone's
    radio is its URI's (a ``radio`` key that disagrees is refused); a USB link has none."""
    from groundstation.config.station_config import config_to_data, radio_groups

    text = ('[radio]\nprotocol = "inline"\n[[radios]]\nindex = 1\nprotocol = "legacy"\n'
            + _on_radio("a", "udp://127.0.0.1:19850", (-0.5, 0.5), radio="0")
            + _on_radio("b", "udp://127.0.0.1:19851", (0.5, -0.5), radio="0")
            + _on_radio("c", "udp://127.0.0.1:19852", (0.5, 0.5), radio="1")
            + _on_radio("d", "udp://127.0.0.1:19853", (-0.5, -0.5)))
    cfg = load_config(write(tmp_path, text))
    groups = radio_groups(cfg)
    assert [(g.label, g.drones, g.profile.name) for g in groups] == [
        ("radio 0", (0, 1), "inline"), ("radio 1", (2,), "legacy"), ("d's own radio", (3,), "inline")]
    assert parse_config(config_to_data(cfg), cfg.source, cfg.name) == cfg      # a flight log's replay
    refused(tmp_path, _on_radio("a", "radio://0/80/2M/E7E7E7E701", (0.5, 0.5), radio="1"),
            "drones[0].radio", "Crazyradio 0")
    refused(tmp_path, _on_radio("a", "usb://0", (0.5, 0.5), radio="1"), "drones[0].radio", "no Crazyradio")
    refused(tmp_path, _on_radio("a", "sim://", (0.5, 0.5), radio="-1"), "drones[0].radio", "0..255")
    refused(tmp_path, ONE_DRONE + "[[radios]]\nindex = 0\n[[radios]]\nindex = 0\n", "radios[1].index")
    refused(tmp_path, ONE_DRONE + '[radio]\nprotocol = "fast"\n', "radio.protocol", "legacy, inline")

"""``groundstation bench control``: the thesis's control results, reproduced in the lockstep simulator.

(a) §3.5 cascade: position SMC + attitude SMC (1 kHz, ZOH) on the physics with +80 % mass, +5 %
    inertia, 0.1 cos(3t) N on all axes and the rotor dynamics; constant reference and helix. The
    attitude SMC flies the gains for the simulated rotors (``AttitudeSmcGains.simulated_rotors``);
    the thesis's Table 3.1 attitude gains are run too, to show they do not hold on 70 ms rotors.
(b) Chapter 5 set-up: position SMC on the ground at 100 Hz -> RPYT setpoints -> the simulated
    firmware (PID attitude, its own estimator, yaw starting at 0) for every initial heading.
(c) Table 5.1 robustness: +3 g payload and a 2.5 V battery, no retuning, SMC versus integral LQR,
    for a z step.
(d) Thrust-map mismatch: polynomial map against battery-compensated firmware and the other way.

Deterministic: fixed seeds, lockstep time. Prints a table and writes JSON with ``--json``.
"""

from __future__ import annotations

import datetime
import json
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from groundstation.bench.bench_sim import write_bench_json
from groundstation.control.attitude.attitude_smc import AttitudeSmc, AttitudeSmcGains
from groundstation.control.attitude.desired_attitude import desired_attitude
from groundstation.control.math import quaternion as quat
from groundstation.control.position.command_conversion import thrust_vector_to_attitude_command
from groundstation.control.position.lqr_position import IntegralLqrPosition
from groundstation.control.position.position_smc import PositionReference, PositionSmc, PositionSmcGains
from groundstation.control.vehicle.disturbances import SinusoidalWrench
from groundstation.control.vehicle.params import CRAZYFLIE_2_0, CRAZYFLIE_2_0_SIMULATED, CrazyflieParams
from groundstation.control.vehicle.thrust_map import LinearThrustMap, PolynomialThrustMap
from groundstation.drivers.crazyradio.crtp import Port, encode
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig, SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.server import advance
from groundstation.drivers.crazyradio.sim.thrust_calibration import hover_calibrated_map
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig
from groundstation.planning.reference.reference_trajectories import Helix, Hover
from groundstation.station.sim_firmware_build import SIM_CALIBRATION_V


@dataclass(frozen=True)
class TrackingResult:
    rmse_m: tuple[float, float, float]
    max_error_m: tuple[float, float, float]
    diverged: bool

    def as_dict(self) -> dict:
        return {"rmse_m": [round(v, 5) for v in self.rmse_m],
                "max_error_m": [round(v, 5) for v in self.max_error_m], "diverged": self.diverged}


def _errors(errors: list[np.ndarray]) -> TrackingResult:
    e = np.array(errors)
    bad = not np.all(np.isfinite(e)) or (e.size and np.abs(e).max() > 2.0)
    if e.size == 0 or not np.all(np.isfinite(e)):
        return TrackingResult((math.inf,) * 3, (math.inf,) * 3, True)
    return TrackingResult(tuple(np.sqrt(np.mean(e * e, axis=0))), tuple(np.abs(e).max(axis=0)), bool(bad))


# ----------------------------------------------------------------------------------- (a) cascade


def run_cascade(reference: Callable[[float], PositionReference], duration: float = 12.0,
                plant: CrazyflieParams | None = None, settle_s: float = 2.0,
                seed: int = 1, battery_voltage: float = 3.7,
                attitude_gains: AttitudeSmcGains | None = None) -> TrackingResult:
    """Position SMC + attitude SMC at 1 kHz on the perturbed plant (thesis §3.5; position gains
    Table 3.1). ``attitude_gains`` default :meth:`AttitudeSmcGains.simulated_rotors` (the boundary
    layer within the simulated rotors' bandwidth); ``AttitudeSmcGains.cascade()`` is the thesis's
    Table 3.1, which loses attitude on the simulated 70 ms rotors.

    At the thesis's 3.7 V the +80 % mass needs 89 % of the rotors' maximum thrust (0.477 of
    0.538 N), so the 0.1 N disturbance and any attitude correction saturate the rotors; the bench
    also runs it at a full battery (4.2 V, 0.69 N) to separate the controller from that limit."""
    from groundstation.control.position.position_smc import PositionLimits

    nominal = CRAZYFLIE_2_0.perturbed(battery_voltage=battery_voltage)
    true = (plant or CRAZYFLIE_2_0_SIMULATED).perturbed(mass_factor=1.8, inertia_factor=1.05,
                                                        battery_voltage=battery_voltage)
    disturbance = SinusoidalWrench(amplitude=0.1, angular_frequency=3.0)
    world = SimWorld([true], WorldConfig(seed=seed), disturbances=[disturbance],
                     initial_positions=[list(reference(0.0).position)])
    hover = math.sqrt(true.weight / (4 * true.k_l))
    world.fleet.set_state(0, position=reference(0.0).position, rotor_speed=[hover] * 4)
    position = PositionSmc(nominal, PositionSmcGains.cascade(), limits=PositionLimits.for_params(nominal))
    attitude = AttitudeSmc(nominal, attitude_gains or AttitudeSmcGains.simulated_rotors(),
                           battery_voltage=battery_voltage)
    errors = []
    dt = world.dt
    for k in range(round(duration / dt)):
        t = k * dt
        s = world.state(0)
        ref = reference(t)
        out = position.update(t, tuple(s.position), tuple(s.velocity), ref)
        q_d, thrust = desired_attitude(out.thrust_vector_n, ref.yaw_rad)
        cmd = attitude.update(t, tuple(s.quaternion), tuple(s.angular_velocity), tuple(q_d), thrust)
        world.set_motor_duty(list(cmd.duty), index=0)
        world.step(1)
        if t >= settle_s:
            errors.append(np.asarray(world.state(0).position) - np.asarray(reference(t + dt).position))
        if not np.all(np.isfinite(s.position)) or abs(s.position[2]) > 50:
            break
    return _errors(errors)


# ----------------------------------------------------------------------------------- (b) radio path


def _rpyt(roll: float, pitch: float, yaw_rate: float, thrust: int) -> bytes:
    """The datagram cflib's ``send_setpoint(roll, pitch, yawrate, thrust)`` sends: it negates pitch
    (CFL commander.py), which the firmware then reads as its legacy nose-up pitch."""
    return encode(Port.SETPOINT_RPYT, 0, struct.pack("<fffH", roll, -pitch, yaw_rate, thrust))


def run_ground_loop(heading_deg: float = 0.0, target=(0.0, 0.0, 0.3), duration: float = 10.0,
                    settle_s: float = 5.0, battery_compensated: bool = True, thrust_map=None,
                    plant: CrazyflieParams | None = None, seed: int = 2,
                    controller: str = "smc", reference=None,
                    gains: PositionSmcGains | None = None,
                    battery_override_v: float | None = None) -> tuple[TrackingResult, list]:
    """The thesis's chapter-5 set-up: a 100 Hz ground loop sends RPYT setpoints to the simulated
    firmware, whose PID does the attitude; feedback is the mocap truth (the estimation issue's
    filter will replace it). The drone starts on the floor facing ``heading_deg``; its onboard
    yaw estimate starts at 0 whatever the heading, as on a real Crazyflie."""
    vehicle = plant or CRAZYFLIE_2_0_SIMULATED
    world = SimWorld([vehicle], WorldConfig(seed=seed), initial_positions=[[target[0], target[1], 0.0]])
    heading = math.radians(heading_deg)
    world.fleet.set_state(0, position=(target[0], target[1], 0.0),
                          quaternion=quat.from_euler_zyx(0.0, 0.0, heading))
    fw = SimulatedCrazyflie(world, 0, SimFirmwareConfig(battery_compensated=battery_compensated))
    if battery_override_v is not None:
        fw.set_battery_voltage_override(battery_override_v)
    advance(world, [fw], 700)  # gyro calibration, pre-flight checks
    fw.handle(_rpyt(0.0, 0.0, 0.0, 0))  # release the thrust lock
    tmap = thrust_map or hover_calibrated_map(vehicle, battery_compensated, SIM_CALIBRATION_V)
    nominal = CRAZYFLIE_2_0
    ctl = (PositionSmc(nominal, gains or PositionSmcGains.cascade()) if controller == "smc"
           else IntegralLqrPosition(nominal))
    ref_fn = reference or Hover(tuple(target))
    errors, trace = [], []
    t0 = world.time
    for k in range(round(duration * 100)):
        t = k * 0.01
        s = world.state(0)
        yaw = quat.to_euler_zyx(s.quaternion)[2]
        ref = ref_fn(t)
        ref = PositionReference(ref.position, ref.velocity, ref.acceleration, heading)
        out = ctl.update(t, tuple(s.position), tuple(s.velocity), ref)
        cmd = thrust_vector_to_attitude_command(out.thrust_vector_n, heading, float(yaw), tmap,
                                                battery_voltage=fw.battery_voltage)
        fw.handle(_rpyt(cmd.roll_deg, cmd.pitch_deg, cmd.yaw_rate_dps, cmd.thrust))
        advance(world, [fw], 10)
        p = world.state(0).position
        trace.append((world.time - t0, *p))
        if t >= settle_s:
            errors.append(np.asarray(p) - np.asarray(ref_fn(t + 0.01).position))
        if not np.all(np.isfinite(p)) or np.abs(np.asarray(p) - np.asarray(target)).max() > 5.0:
            errors.append(np.full(3, math.inf))
            break
    return _errors(errors), trace


def heading_sweep(duration: float = 10.0) -> dict:
    results = {}
    for heading in range(-180, 181, 30):
        r, _ = run_ground_loop(float(heading), duration=duration)
        results[heading] = r
    rmse = [math.sqrt(sum(v * v for v in r.rmse_m)) for r in results.values()]
    return {"max_rmse_m": round(max(rmse), 5), "diverged": sum(r.diverged for r in results.values()),
            "per_heading": {str(h): r.as_dict() for h, r in results.items()}}


# ----------------------------------------------------------------------------------- (c) robustness


def step_metrics(trace: list, t_step: float, z0: float, z1: float) -> dict:
    t = np.array([row[0] for row in trace])
    z = np.array([row[3] for row in trace])
    after = t >= t_step
    tt, zz = t[after] - t_step, z[after]
    span = z1 - z0
    overshoot = max(0.0, (zz.max() - z1) / span * 100.0) if span > 0 else 0.0
    rise = math.nan
    lo, hi = z0 + 0.1 * span, z0 + 0.9 * span
    i_lo = np.argmax(zz >= lo) if np.any(zz >= lo) else None
    i_hi = np.argmax(zz >= hi) if np.any(zz >= hi) else None
    if i_lo is not None and i_hi is not None:
        rise = float(tt[i_hi] - tt[i_lo])
    tail = zz[tt >= tt[-1] - 1.0]
    return {"overshoot_pct": round(overshoot, 2), "rise_time_s": round(rise, 3),
            "sse_m": round(float(abs(tail.mean() - z1)), 4)}


def robustness(controller: str, battery_v: float = 2.5) -> dict:
    """z step 0.3 -> 0.6 m at t = 6 s on the raw-PWM firmware (the thesis's), nominal (fresh
    battery) versus +3 g payload and a battery held at ``battery_v`` — no retuning."""
    z0, z1, t_step = 0.3, 0.6, 6.0

    def ref(t: float) -> PositionReference:
        return PositionReference((0.0, 0.0, z0 if t < t_step else z1), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    out = {}
    for label, plant, volts in (
            ("nominal", CRAZYFLIE_2_0_SIMULATED, None),
            ("perturbed", CRAZYFLIE_2_0_SIMULATED.perturbed(payload_grams=3.0), battery_v)):
        _, trace = run_ground_loop(0.0, target=(0.0, 0.0, z0), duration=14.0, settle_s=100.0,
                                   plant=plant, controller=controller, reference=ref,
                                   battery_compensated=False, battery_override_v=volts)
        out[label] = step_metrics(trace, t_step, z0, z1)
        z = np.array([row[3] for row in trace])
        out[label]["diverged"] = bool(not np.all(np.isfinite(z)) or z.max() > 3.0)
        out[label]["reached_target"] = bool(np.any(z >= z1 - 0.05))
    n, p = out["nominal"], out["perturbed"]
    out["overshoot_diff_pct"] = round(p["overshoot_pct"] - n["overshoot_pct"], 2)
    out["rise_time_diff_s"] = round(p["rise_time_s"] - n["rise_time_s"], 3)
    out["sse_diff_m"] = round(p["sse_m"] - n["sse_m"], 4)
    return out


# ----------------------------------------------------------------------------------- command


def run_bench_control(json_path: str | None, quick: bool = False) -> int:
    t0 = time.perf_counter()
    dur = 6.0 if quick else 12.0
    print("bench control: thesis scenarios in the lockstep simulator (deterministic seeds)")
    cascade = {}
    for volts in (3.7, 4.2):
        constant = run_cascade(Hover((0.2, 0.2, 0.5)), duration=dur, battery_voltage=volts)
        helix = run_cascade(Helix(centre=(0.0, 0.0, 0.5)), duration=dur, battery_voltage=volts)
        cascade[volts] = (constant, helix)
        print(f"  (a) cascade SMC at {volts} V, +80 % mass, +5 % inertia, 0.1 cos 3t N, attitude gains "
              f"for the 70 ms rotors:\n"
              f"      constant RMSE {_fmt(constant.rmse_m)} m, max {_fmt(constant.max_error_m)} m\n"
              f"      helix    RMSE {_fmt(helix.rmse_m)} m, max {_fmt(helix.max_error_m)} m", flush=True)
    constant, helix = cascade[4.2]
    thesis_gains = run_cascade(Hover((0.2, 0.2, 0.5)), duration=dur, battery_voltage=4.2,
                               attitude_gains=AttitudeSmcGains.cascade())
    print(f"      with the thesis's Table 3.1 attitude gains (beta/eps = 3500 1/s) at 4.2 V: constant RMSE "
          f"{_fmt(thesis_gains.rmse_m)} m, max {_fmt(thesis_gains.max_error_m)} m"
          f"{', diverged' if thesis_gains.diverged else ''}", flush=True)
    sweep = heading_sweep(duration=8.0 if quick else 10.0)
    print(f"  (b) ground SMC -> RPYT -> firmware PID, headings -180..180: max RMSE "
          f"{sweep['max_rmse_m'] * 100:.2f} cm, diverged {sweep['diverged']}", flush=True)
    print("  (c) +3 g and a low battery vs nominal, raw-PWM firmware, z step 0.3 -> 0.6 m, no retuning "
          "(thesis Table 5.1 at 2.5 V: SMC 6 %, 0.34 s, 0.01 m; LQR 56 %, 6.14 s, 0.03 m)")
    robust = {}
    for volts in (2.5, 3.3):
        robust[volts] = {"smc": robustness("smc", volts), "lqr": robustness("lqr", volts)}
        for name in ("smc", "lqr"):
            r = robust[volts][name]
            note = "" if r["perturbed"]["reached_target"] else "  (perturbed drone never reached 0.6 m)"
            print(f"      {volts} V {name.upper()}: overshoot diff {r['overshoot_diff_pct']:+.1f} %, rise "
                  f"time diff {r['rise_time_diff_s']:+.2f} s, steady-state error diff "
                  f"{r['sse_diff_m']:+.3f} m{note}", flush=True)
    smc, lqr = robust[3.3]["smc"], robust[3.3]["lqr"]
    poly_vs_comp, _ = run_ground_loop(0.0, battery_compensated=True, thrust_map=PolynomialThrustMap())
    lin_vs_raw, _ = run_ground_loop(0.0, battery_compensated=False, thrust_map=LinearThrustMap())
    print(f"  (d) thrust-map mismatch: polynomial map on compensated firmware RMSE "
          f"{_fmt(poly_vs_comp.rmse_m)} m; linear map on raw firmware RMSE {_fmt(lin_vs_raw.rmse_m)} m")
    report = {
        "benchmark": "control",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "cascade_constant": constant.as_dict(), "cascade_helix": helix.as_dict(),
        "cascade_at_3_7_v": {"constant": cascade[3.7][0].as_dict(), "helix": cascade[3.7][1].as_dict()},
        "cascade_attitude_gains": {"preset": "simulated_rotors",
                                   **_gains_dict(AttitudeSmcGains.simulated_rotors())},
        "cascade_thesis_table_3_1_attitude_gains": {"battery_v": 4.2, "constant": thesis_gains.as_dict()},
        "hover_heading_sweep": sweep,
        "robustness": {"battery_v": 3.3, "smc": smc, "lqr": lqr},
        "robustness_thesis_2_5_v": {"battery_v": 2.5, **robust[2.5]},
        "thrust_map_mismatch": {"polynomial_on_compensated": poly_vs_comp.as_dict(),
                                "linear_on_raw": lin_vs_raw.as_dict()},
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(f"  ({report['wall_s']} s of wall time)")
    if json_path and not write_bench_json(json_path,
                                          json.dumps(_json_safe(report), indent=2, allow_nan=False)):
        return 2
    return 0


def _json_safe(value):
    """Plain floats, and None where a figure does not exist (NaN is not JSON)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, bool | int | str) or value is None:
        return value
    f = float(value)
    return f if math.isfinite(f) else None


def _fmt(v: tuple[float, float, float]) -> str:
    return "[" + ", ".join(f"{x:.4f}" for x in v) + "]"


def _gains_dict(gains: AttitudeSmcGains) -> dict:
    return {"lambda_q": [round(v, 4) for v in gains.lambda_q], "beta0": list(gains.beta0),
            "epsilon": [round(v, 4) for v in gains.epsilon]}

"""``groundstation physics-demo``: the Crazyflie 2.0 model flown open-loop, with a summary.

Until the full pipeline exists this is what ``make run`` runs: a handful of short lockstep flights
that show the model of SPEC chapter 1 behaving as the physics says, each with the figure a person
would check.
"""

from __future__ import annotations

import math
import time

import numpy as np

from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.mixer import allocate_rotor_speeds
from groundstation.control.vehicle.motor_model import MotorInputMap, duty_for_rotor_speed, static_thrust_grams
from groundstation.control.vehicle.params import BITCRAZE_THRUST_TABLE, CrazyflieParams
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig


def _hover_world(p: CrazyflieParams, config: WorldConfig, height: float) -> tuple[SimWorld, list[float]]:
    world = SimWorld([p], config, initial_positions=[[0.0, 0.0, height]])
    omega = allocate_rotor_speeds(p, p.weight, np.zeros(3))
    world.fleet.set_state(0, position=(0.0, 0.0, height), rotor_speed=omega)
    duty = [duty_for_rotor_speed(p, float(w)) for w in omega]
    world.set_motor_duty(duty, index=0)
    return world, duty


def run_physics_demo(step: float = 1e-3, integrator: str = "rk4") -> int:
    config = WorldConfig(step=step, integrator=integrator)
    p = CrazyflieParams()
    rows: list[tuple[str, str, str]] = []
    wall0 = time.perf_counter()
    sim_total = 0.0

    # 1. Hover: rotor speeds from M⁻¹ (2.9b), duty through the steady-state inverse of (2.35).
    world, duty = _hover_world(p, config, 1.0)
    world.run_for(10.0)
    sim_total += world.time
    dz = abs(world.state(0).position[2] - 1.0)
    rows.append(("hover 10 s at 1 m (M⁻¹ speeds)", f"altitude error {dz * 1e3:.3f} mm",
                 f"duty {duty[0] * 100:.1f} % per motor"))

    # 2. Free fall from 1 m with the motors off: compare the touchdown time with sqrt(2h/g).
    world = SimWorld([p], config, initial_positions=[[0.0, 0.0, 1.0]])
    while not world.state(0).on_ground and world.time < 2.0:
        world.step(1)
    sim_total += world.time
    t_ideal = math.sqrt(2.0 / p.gravity)
    rows.append(("free fall from 1 m, motors off", f"floor after {world.time:.3f} s",
                 f"drag-free {t_ideal:.3f} s, impact {world.fleet.last_impact_speed[0]:.2f} m/s"))

    # 3. Take-off from the floor at 60 % duty, then rest on the floor at 20 % duty.
    world = SimWorld([p], config)
    world.set_motor_duty([0.6] * 4, index=0)
    world.run_for(1.0)
    z_up = world.state(0).position[2]
    world.set_motor_duty([0.2] * 4, index=0)
    world.run_for(3.0)
    sim_total += world.time
    s = world.state(0)
    rows.append(("take-off at 60 % duty for 1 s", f"climbed to {z_up:.2f} m",
                 f"then at 20 %: z = {s.position[2]:.3f} m, on floor: {s.on_ground}"))

    # 4. Pure yaw torque (2.6): rotors 2 and 4 faster than 1 and 3.
    world, duty = _hover_world(p, config, 1.0)
    omega = allocate_rotor_speeds(p, p.weight, np.array([0.0, 0.0, 2e-6]))
    world.set_motor_duty([duty_for_rotor_speed(p, float(w)) for w in omega], index=0)
    world.run_for(1.0)
    sim_total += world.time
    s = world.state(0)
    roll, pitch, _yaw = quat.to_euler_zyx(s.quaternion)
    rows.append(("yaw torque 2e-6 N·m for 1 s", f"yaw rate {s.angular_velocity[2]:.2f} rad/s",
                 f"roll {math.degrees(roll):.2g}°, pitch {math.degrees(pitch):.2g}°"))

    # 5. The same hover duty with the thesis's +80 % mass: open loop cannot hold it.
    heavy = p.perturbed(mass_factor=1.8)
    world = SimWorld([heavy], config, initial_positions=[[0.0, 0.0, 1.0]])
    world.fleet.set_state(0, position=(0.0, 0.0, 1.0),
                          rotor_speed=allocate_rotor_speeds(p, p.weight, np.zeros(3)))
    world.set_motor_duty(duty, index=0)
    world.run_for(1.0)
    sim_total += world.time
    rows.append(("nominal hover duty, mass +80 %", f"z = {world.state(0).position[2]:.2f} m after 1 s",
                 "the position SMC must absorb this"))

    # 6. Static thrust against Bitcraze's thrust stand.
    worst = 0.0
    for pct, grams, *_ in BITCRAZE_THRUST_TABLE:
        if 20.0 <= pct <= 90.0:
            worst = max(worst, abs(static_thrust_grams(p, pct / 100.0, 3.7) - grams) / grams)
    hmap = MotorInputMap(p)
    rows.append(("static thrust vs Bitcraze table", f"worst error {worst * 100:.1f} %",
                 f"20-90 % duty at 3.7 V; h(50 %) = {hmap.drive_ratio(0.5):.3f}"))

    wall = time.perf_counter() - wall0
    width = max(len(r[0]) for r in rows)
    print("Crazyflie 2.0 physics demo (SPEC chapter 1; open loop: the plant alone, no controller; "
          "`groundstation sim` flies the whole pipeline)")
    print(f"  step {step * 1e3:g} ms, {integrator}, mass {p.mass * 1e3:.0f} g, "
          f"hover {p.hover_rotor_speed:.0f} rad/s, max thrust {p.max_thrust:.3f} N")
    for what, result, note in rows:
        print(f"  {what:<{width}}  {result:<28}  {note}")
    print(f"  simulated {sim_total:.1f} s in {wall:.2f} s of wall time "
          f"({sim_total / wall:.0f}x real time)")
    return 0

"""A Rerun recording of planner flights: drones, their paths, goals and the obstacles, in 3-D over time.

``groundstation bench mpc --rrd flights.rrd`` writes one; open it with ``rerun flights.rrd``. Each
scenario is a top-level entity (``obstacle``, ``swap4`` …) so that they can be shown one at a time.
World frame, z up, metres; the timeline ``sim_time`` is the simulated time in seconds. Drones are
drawn as spheres of the Crazyflie's half size l = 0.046 m, ellipsoids with their half-axes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr

from groundstation.planning.scene.obstacles import CRAZYFLIE_HALF_SIZE_M, Ellipsoid

#: Drone positions are logged at this rate [Hz]: enough to scrub through, small files.
LOG_RATE_HZ = 10.0
_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127)]


class PlannerRecording:
    """One .rrd file; :meth:`add_scenario` per scenario, :meth:`close` (or ``with``) to finish."""

    def __init__(self, path: str | Path, application_id: str = "crazyflie-groundstation-bench-mpc") -> None:
        self.path = Path(path)
        self._rec = rr.RecordingStream(application_id=application_id)
        self._rec.save(str(self.path))
        self._rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def add_scenario(self, name: str, flights: Sequence, ellipsoids: Sequence[Ellipsoid] = ()) -> None:
        """``flights``: records with ``name``, ``goal`` (3,), ``times`` [s] and ``positions`` (N, 3)."""
        rec = self._rec
        for k, e in enumerate(ellipsoids):
            quat = _rotation_to_quaternion_xyzw(np.asarray(e.rotation))
            rec.log(f"{name}/obstacles/{k}",
                    rr.Ellipsoids3D(centers=[e.centre], half_sizes=[e.half_axes], quaternions=[quat],
                                    colors=[(200, 60, 60, 90)], fill_mode="solid"), static=True)
        for j, f in enumerate(flights):
            colour = _COLOURS[j % len(_COLOURS)]
            path = np.asarray(f.positions)
            times = np.asarray(f.times)
            rec.log(f"{name}/{f.name}/path", rr.LineStrips3D([path], colors=[colour], radii=0.005),
                    static=True)
            rec.log(f"{name}/{f.name}/goal", rr.Points3D([f.goal], colors=[colour], radii=0.02), static=True)
            step = max(1, round(1.0 / (LOG_RATE_HZ * max(float(np.median(np.diff(times))), 1e-6))))
            for t, p in zip(times[::step], path[::step], strict=True):
                rec.set_time("sim_time", duration=float(t))
                rec.log(f"{name}/{f.name}/drone",
                        rr.Points3D([p], colors=[colour], radii=CRAZYFLIE_HALF_SIZE_M, labels=[f.name]))

    def close(self) -> None:
        self._rec.flush()
        self._rec.disconnect()

    def __enter__(self) -> PlannerRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _rotation_to_quaternion_xyzw(r: np.ndarray) -> list[float]:
    """Rotation matrix (obstacle → world) to Rerun's scalar-last quaternion."""
    from scipy.spatial.transform import Rotation

    return [float(v) for v in Rotation.from_matrix(r).as_quat()]

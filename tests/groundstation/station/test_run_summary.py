"""The run summary's clearance tracker: minimum clearances and contact events, measured in batches."""

from __future__ import annotations

import numpy as np

from groundstation.planning.scene.obstacles import CRAZYFLIE_HALF_SIZE_M, Ellipsoid, ellipsoid_distance
from groundstation.station.run_summary import ClearanceTracker, DroneRecord

OBSTACLE = Ellipsoid((0.0, 0.0, 1.0), (0.3, 0.3, 0.4))


def _fly(path: np.ndarray, flush_every: int, airborne=None):
    recs = [DroneRecord("cf1"), DroneRecord("cf2")]
    tracker = ClearanceTracker(recs, [OBSTACLE], flush_every=flush_every)
    far = np.array([3.0, 3.0, 1.0])
    for k, p in enumerate(path):
        tracker.update(np.stack([p, far]), airborne[k] if airborne is not None else (True, True))
    return tracker, recs


def test_contacts_and_minimum_clearance_do_not_depend_on_the_batch_size():
    # cf1 flies through the obstacle twice along x (in, out, in again, out)
    x = np.concatenate([np.linspace(-1.0, 1.0, 137), np.linspace(1.0, -1.0, 137)])
    path = np.column_stack([x, np.zeros_like(x), np.full_like(x, 1.0)])
    results = []
    for every in (1, 7, 100, 1000):
        tracker, recs = _fly(path, every)
        results.append((tracker.collisions, recs[0].contacts_obstacle, recs[0].min_clearance_obstacle,
                        recs[0].min_clearance_drone))
    assert all(r == results[0] for r in results), results
    collisions, contacts, clearance, _ = results[0]
    assert collisions == 2 and contacts == 2
    # deepest point: the centre, −(1 − 0) r_min less the drone's half size
    assert abs(clearance - (-0.3 - CRAZYFLIE_HALF_SIZE_M)) < 0.01


def test_a_drone_on_the_floor_is_not_measured():
    path = np.tile([0.0, 0.0, 1.0], (50, 1))            # inside the obstacle, but not airborne
    tracker, recs = _fly(path, 10, airborne=[(False, False)] * 50)
    assert tracker.collisions == 0 and recs[0].min_clearance_obstacle == np.inf


def test_ellipsoid_distance_newton_agrees_with_a_dense_surface_sample():
    rng = np.random.default_rng(4)
    c, s = np.cos(0.4), np.sin(0.4)
    e = Ellipsoid((0.2, -0.1, 0.9), (0.5, 0.2, 0.35), rotation=np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]))
    u, v = np.meshgrid(np.linspace(0, np.pi, 400), np.linspace(0, 2 * np.pi, 800))
    local = np.column_stack([np.sin(u).ravel() * np.cos(v).ravel(), np.sin(u).ravel() * np.sin(v).ravel(),
                             np.cos(u).ravel()]) * np.asarray(e.half_axes)
    surface = local @ e.rotation.T + e.centre
    pts = rng.uniform(-2.0, 2.0, (40, 3)) + e.centre
    d = ellipsoid_distance(e, pts)
    for p, di in zip(pts, d, strict=True):
        if di > 0:
            brute = np.min(np.linalg.norm(surface - p, axis=1))
            assert brute - 2e-3 <= di <= brute + 1e-9      # never above the sampled distance

"""Motive's streaming frame to the ground station's world frame (Z up).

Motive streams Y-up by default ("Up Axis" in its streaming settings), optionally Z-up. The
ground station's world frame is right-handed with z up and x forward. From Y-up the conversion is
the rotation of +90° about x: ``(x, y, z)_world = (x, -z, y)_motive``, and a rigid body's
orientation is conjugated by the same rotation, ``q_world = r ⊗ q_motive ⊗ r*``, so that a body
created level in Motive (its local axes along Motive's) is level in the world with its local z
up. Motive sends quaternions as x, y, z, w; the ground station uses w, x, y, z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

UP_AXES = ("y", "z")

_H = math.sqrt(0.5)


@dataclass(frozen=True)
class AxisConvention:
    """How to turn Motive's streamed poses into world poses; ``up_axis`` is Motive's setting."""

    up_axis: str = "y"

    def __post_init__(self) -> None:
        if self.up_axis not in UP_AXES:
            raise ValueError(f"up_axis must be 'y' or 'z' (Motive's streaming Up Axis), "
                             f"got {self.up_axis!r}")

    def position_to_world(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        if self.up_axis == "z":
            return (p[0], p[1], p[2])
        return (p[0], -p[2], p[1])

    def position_from_world(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        if self.up_axis == "z":
            return (p[0], p[1], p[2])
        return (p[0], p[2], -p[1])

    def quaternion_to_world(self, q_xyzw: tuple[float, float, float, float]
                            ) -> tuple[float, float, float, float]:
        """Motive xyzw (its frame) -> world wxyz."""
        x, y, z, w = q_xyzw
        if self.up_axis == "z":
            return (w, x, y, z)
        # r ⊗ q ⊗ r* with r = (cos 45°, sin 45°, 0, 0) maps the vector part like the positions.
        return (w, x, -z, y)

    def quaternion_from_world(self, q_wxyz: tuple[float, float, float, float]
                              ) -> tuple[float, float, float, float]:
        """World wxyz -> Motive xyzw (its frame)."""
        w, x, y, z = q_wxyz
        if self.up_axis == "z":
            return (x, y, z, w)
        return (x, z, -y, w)

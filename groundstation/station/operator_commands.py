"""What an operator (Ctrl-C) or a scenario's schedule asks of every pipeline, applied once per tick.

Ctrl-C: the first lands every flying drone, the second lands at once, the third cuts the motors.
A scenario's ``emergency_stop`` and ``land`` entries of ``[[sim.faults]]`` are requested when the
run's clock passes their ``start_s``. Both loops (lockstep and real time) use this one object; its
requests reach the pipelines as typed messages through the fleet shell (recorded like any input).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from groundstation.config.station_config import FaultConfig

if TYPE_CHECKING:
    from groundstation.station.fleet import FleetShell

_PRESSES = {1: "land", 2: "land_now"}
SCHEDULED = ("emergency_stop", "land")


class OperatorCommands:
    def __init__(self, fleet: FleetShell, faults: Sequence[FaultConfig]) -> None:
        self.fleet = fleet
        self.scheduled = [(j, f) for j, f in enumerate(faults) if f.kind in SCHEDULED]
        self.interrupts = 0
        self._handled = 0
        self._done: set[int] = set()

    def interrupt(self) -> None:
        """One Ctrl-C (safe from a signal handler: it only counts; :meth:`apply` acts)."""
        self.interrupts += 1

    def apply(self, t: float) -> None:
        while self._handled < self.interrupts:
            self._handled += 1
            self.fleet.request(_PRESSES.get(self._handled, "emergency_stop"))
        for j, f in self.scheduled:
            if j not in self._done and t >= f.start_s:
                self._done.add(j)
                self.fleet.request(f.kind, [i for i, p in enumerate(self.fleet.pipelines)
                                            if f.drone is None or f.drone == p.name])

"""Explicit fixed-step Runge-Kutta tableaus for the simulator (SPEC §2.4 and [A-21]).

The thesis integrated its plant with a fixed-step explicit 5th-order Runge-Kutta method; the exact
tableau is unknown [A-21]. :data:`DORMAND_PRINCE_5` uses the 5th-order Dormand-Prince weights
without step control, as SPEC suggests. :data:`RK4` is the classical 4th-order method, the default
because it needs four stages instead of six.
"""

from __future__ import annotations

from dataclasses import dataclass

from groundstation.control.parameter_error import ParameterError


@dataclass(frozen=True)
class ButcherTableau:
    """An explicit Runge-Kutta method: nodes ``c``, strictly lower-triangular ``a``, weights ``b``."""

    name: str
    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    order: int

    def __post_init__(self) -> None:
        s = len(self.c)
        if len(self.b) != s or len(self.a) != s:
            raise ValueError(f"tableau {self.name}: c, a and b must have {s} stages")
        for i, row in enumerate(self.a):
            if len(row) != i:
                raise ValueError(f"tableau {self.name}: row {i} of a must have {i} entries")

    @property
    def stages(self) -> int:
        return len(self.c)

    @property
    def distinct_nodes(self) -> tuple[float, ...]:
        """Sorted distinct values of ``c`` (the fractions of a step where inputs are needed)."""
        return tuple(sorted(set(self.c)))


RK4 = ButcherTableau(
    name="rk4",
    c=(0.0, 0.5, 0.5, 1.0),
    a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
    b=(1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0),
    order=4,
)

DORMAND_PRINCE_5 = ButcherTableau(
    name="rk5",
    c=(0.0, 1.0 / 5.0, 3.0 / 10.0, 4.0 / 5.0, 8.0 / 9.0, 1.0),
    a=(
        (),
        (1.0 / 5.0,),
        (3.0 / 40.0, 9.0 / 40.0),
        (44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0),
        (19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0),
        (9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0),
    ),
    b=(35.0 / 384.0, 0.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0),
    order=5,
)

TABLEAUS: dict[str, ButcherTableau] = {t.name: t for t in (RK4, DORMAND_PRINCE_5)}


def tableau(name: str) -> ButcherTableau:
    """Look up an integrator by name (``"rk4"`` or ``"rk5"``), with a clear error otherwise."""
    try:
        return TABLEAUS[name]
    except KeyError:
        raise ParameterError(
            f"unknown integrator {name!r}; expected one of {sorted(TABLEAUS)}") from None

"""The planner's QPs against a reference solver: how right are the plans the station applies?

The obstacle MPC (planning/mpc/obstacle_mpc.py) solves its QPs with OSQP at eps = 1e-3 under an
iteration and time limit. With ``ObstacleMpc.qp_log`` set to a list, every tick appends a
:class:`QpRecord`: the QP of the pass whose answer was applied (or of the last pass tried, on a
fallback), P, q, A, l, u as the solver had them, the applied decision vector z (ΔU after clipping,
and the slacks of the soft problem) and what was applied (``kind``). :func:`mpc_accuracy` solves
each QP again with Clarabel at 1e-10 and compares: the applied first move u(k) = u(k−1) + Δu(k)
against the optimum's, and the applied plan's constraint violation on that QP's rows.

Pure: no files, threads or clock. Clarabel is imported when :func:`mpc_accuracy` runs (it is a
bench dependency, installed in the project's venv); without it the function says so.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

FloatArray = np.ndarray

#: The issue's bound on an applied first move's distance to the optimum [m/s].
FIRST_MOVE_TOLERANCE_MPS = 0.02
_INF = 1e19           # a bound at or beyond this is no bound (OSQP_INFTY is 1e30)

KINDS = ("qp", "shifted", "brake")
"""What a tick applied: ``qp`` the solver's answer; ``shifted`` the previous plan shifted by one
sample (a fallback, feasible on this tick's QP); ``brake`` the brake-to-hover fallback."""


@dataclass(frozen=True)
class QpRecord:
    """One planner tick. ``p`` (n, n) symmetric and ``a`` (m, n) sparse; ``q`` (n,), ``l`` and ``u``
    (m,); ``z`` (n,) the applied decision vector on this QP (None for a brake: its moves are not a
    point of this QP); ``first_move`` Δu(k) applied (3,) [m/s per sample]; ``nu`` = 3 H_u, the
    ΔU columns, first in z; ``status`` the solver's; ``kind`` in :data:`KINDS`."""

    p: sp.csc_matrix
    q: FloatArray
    a: sp.csc_matrix
    l: FloatArray  # noqa: E741  (OSQP's name for the lower bounds)
    u: FloatArray
    z: FloatArray | None
    first_move: FloatArray
    nu: int
    status: str
    kind: str
    soft: bool = False


def violation(record: QpRecord, z: FloatArray) -> float:
    """Largest violation of l ≤ A z ≤ u by ``z`` [the rows' units: m for the constraint points,
    m/s for the commands]; 0 when every row holds."""
    az = record.a @ z
    lo = np.where(record.l > -_INF, record.l - az, 0.0)
    hi = np.where(record.u < _INF, az - record.u, 0.0)
    return float(max(lo.max(initial=0.0), hi.max(initial=0.0), 0.0))


def solve_reference(record: QpRecord, tol: float = 1e-10) -> FloatArray | None:
    """min ½ zᵀ P z + qᵀ z s.t. l ≤ A z ≤ u with Clarabel at ``tol``; None if it finds no solution."""
    try:
        import clarabel
    except ImportError as exc:   # a clear message instead of a traceback deep in a bench
        raise RuntimeError("the MPC accuracy check needs the Clarabel solver: "
                           "pip install clarabel (or pip install -e '.[bench]')") from exc
    a = sp.csr_matrix(record.a)
    has_lo, has_hi = record.l > -_INF, record.u < _INF
    is_eq = has_lo & has_hi & (record.l == record.u)
    eq = np.flatnonzero(is_eq)
    lo_rows, hi_rows = np.flatnonzero(has_lo & ~is_eq), np.flatnonzero(has_hi & ~is_eq)
    # Clarabel's form: A x + s = b, s in cones. Equalities (zero cone) first, then A z ≤ u and
    # −A z ≤ −l (nonnegative cone)
    blocks = [a[eq], a[hi_rows], -a[lo_rows]]
    b = np.concatenate((record.u[eq], record.u[hi_rows], -record.l[lo_rows]))
    big_a = sp.csc_matrix(sp.vstack(blocks))
    cones = []
    if len(eq):
        cones.append(clarabel.ZeroConeT(len(eq)))
    cones.append(clarabel.NonnegativeConeT(len(hi_rows) + len(lo_rows)))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    settings.tol_ktratio = 1e-8
    settings.max_iter = 500
    p = sp.csc_matrix(sp.triu(sp.csc_matrix(record.p)))
    solver = clarabel.DefaultSolver(p, np.asarray(record.q, float), big_a, b, cones, settings)
    sol = solver.solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        return None
    return np.asarray(sol.x, float)


def mpc_accuracy(records: Iterable[QpRecord]) -> dict:
    """The applied plans of ``records`` against Clarabel at 1e-10 on the same QPs.

    ``ticks``: records; ``first_move_within_0_02``: share of ticks (0..1) whose applied first move
    u(k) is within 0.02 m/s (each axis) of the optimum's, a fallback counting only if its move
    happens to be; ``max_first_move_error_mps``: largest such distance where the solver's answer
    was applied; ``max_violation_m``: largest constraint violation of an applied plan (solver's
    answers and shifted plans) on its QP's rows; ``fallbacks`` by kind; ``reference_failed``: QPs
    Clarabel could not solve (left out of the shares' numerator and denominator)."""
    ticks = within = failed = 0
    max_err = 0.0
    max_viol = 0.0
    kinds = dict.fromkeys(KINDS, 0)
    worst: dict = {}
    for r in records:
        ticks += 1
        kinds[r.kind] = kinds.get(r.kind, 0) + 1
        if r.z is not None:
            v = violation(r, r.z)
            if v > max_viol:
                max_viol = v
                worst["violation"] = {"tick": ticks - 1, "kind": r.kind, "status": r.status}
        z_ref = solve_reference(r)
        if z_ref is None:
            failed += 1
            continue
        err = float(np.max(np.abs(np.asarray(r.first_move, float) - z_ref[0:3])))
        if err <= FIRST_MOVE_TOLERANCE_MPS:
            within += 1
        if r.kind == "qp" and err > max_err:
            max_err = err
            worst["first_move"] = {"tick": ticks - 1, "status": r.status, "soft": r.soft,
                                   "error_mps": round(err, 4)}
    judged = ticks - failed
    return {"ticks": ticks, "first_move_within_0_02": (within / judged) if judged else math.nan,
            "max_violation_m": max_viol, "max_first_move_error_mps": max_err,
            "fallbacks": {k: n for k, n in kinds.items() if k != "qp"}, "reference_failed": failed,
            "worst": worst}

"""An answer the planner can vouch for: the exact optimum of a small convex QP, with its KKT certificate.

OSQP (ADMM) stops at eps = 1e-3 on its residuals; on the planner's QPs that left applied first
moves up to 0.19 m/s from the optimum even when it reported "solved", and its "solved inaccurate"
and iteration-limited iterates up to 0.38 m/s, violating constraint rows by up to 5 mm (measured
on the swap4 scenario against Clarabel at 1e-10). OSQP's own polishing helps where it
succeeds, but it prints to stdout from C on every solve without an active set, which the control
loop cannot have.

:func:`polish` takes ADMM's answer as the guess of the active set and solves the equality-
constrained QP on it (a dense KKT system: the planner's QPs have 30 ΔU values, 120 with the soft
problem's slacks), then checks the Karush-Kuhn-Tucker conditions: every row within its bounds
and every multiplier of the right sign. For a convex QP these are sufficient, so a point that
passes is the optimum (unique here: P is positive definite, R_Δ > 0 and the slack weights > 0)
to the tolerances' precision. A guess that fails is corrected as a primal-dual active-set method
does (violated rows in, wrong-signed multipliers out) for a few rounds; None if it does not settle.

Convention (OSQP's): min ½ xᵀ P x + qᵀ x s.t. l ≤ A x ≤ u; stationarity P x + q + Aᵀ y = 0 with
y ≥ 0 on rows at their upper bound, y ≤ 0 at their lower bound, 0 on inactive rows. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FloatArray = np.ndarray

#: Row feasibility accepted for a certified point [row units: m, m/s].
PRIMAL_TOL = 1e-7
#: A multiplier of the wrong sign accepted up to this, relative to max(1, |q|∞).
DUAL_TOL = 1e-7
MAX_ROUNDS = 2
_NO_BOUND = 1e19


@dataclass(frozen=True)
class Polished:
    """A certified optimum: ``x`` (n,), multipliers ``y`` (m,), active rows, rounds taken."""

    x: FloatArray
    y: FloatArray
    active: int
    rounds: int


def polish(p: FloatArray, q: FloatArray, a: FloatArray, lower: FloatArray, upper: FloatArray,
           x: FloatArray, y: FloatArray, max_rounds: int = MAX_ROUNDS,
           live_rows: FloatArray | None = None) -> Polished | None:
    """The certified optimum of the QP, or None (module docstring). ``p`` dense symmetric (n, n),
    ``a`` dense (m, n); bounds at ±1e19 or beyond are no bounds; ``live_rows``: ``np.any(a != 0,
    axis=1)`` if the caller keeps it (the planner's A changes less often than it solves). First
    ADMM's (``x``, ``y``) as the guess of the active set (one KKT solve, and up to ``max_rounds``
    corrections); where that does not settle (nearly parallel rows: the tangent planes of
    neighbouring points on one obstacle), :func:`dual_active_set` from scratch."""
    m = a.shape[0]
    # only rows that can bind: the planner's unused slot rows are 0 ≥ −10⁶
    live = np.any(a != 0.0, axis=1) if live_rows is None else live_rows
    # (array methods rather than numpy's module functions: the same reductions, without their
    # Python-level wrappers, which cost more than these small arrays' arithmetic)
    rows = (((lower > -_NO_BOUND) | (upper < _NO_BOUND)) & live).nonzero()[0]
    a_r, lo_r, hi_r, y_r = a[rows], lower[rows], upper[rows], y[rows]
    has_lo, has_hi = lo_r > -_NO_BOUND, hi_r < _NO_BOUND
    ax = a_r @ x
    # OSQP's own guess (polish.c): a row is active at a bound when it is nearer to it than its
    # multiplier is large
    at_lo = has_lo & (ax - lo_r < -y_r)
    at_hi = has_hi & (hi_r - ax < y_r) & ~at_lo
    guess_lo, guess_hi = at_lo, at_hi
    dual_tol = DUAL_TOL * max(1.0, float(np.abs(q).max(initial=0.0)))
    n = p.shape[0]
    for rounds in range(1, max_rounds + 1):
        w = (at_lo | at_hi).nonzero()[0]
        if len(w) > n:
            break                             # degenerate guess: more active rows than unknowns
        a_w = a_r[w]
        kkt = np.zeros((n + len(w), n + len(w)))
        kkt[:n, :n] = p
        kkt[:n, n:] = a_w.T
        kkt[n:, :n] = a_w
        rhs = np.concatenate((-q, np.where(at_lo[w], lo_r[w], hi_r[w])))
        try:
            sol = np.linalg.solve(kkt, rhs)
        except np.linalg.LinAlgError:
            break
        xs, lam = sol[:n], sol[n:]
        ax = a_r @ xs
        viol_lo = has_lo & (ax < lo_r - PRIMAL_TOL)
        viol_hi = has_hi & (ax > hi_r + PRIMAL_TOL)
        wrong = np.zeros(len(rows), dtype=bool)
        wrong[w] = np.where(at_lo[w], lam > dual_tol, lam < -dual_tol)
        if not (viol_lo.any() or viol_hi.any() or wrong.any()):
            y_full = np.zeros(m)
            y_full[rows[w]] = lam
            if certified(p, q, a, lower, upper, xs, y_full):
                return Polished(xs, y_full, len(w), rounds)
            break
        # the primal-dual active-set correction: violated rows in, wrong signs out
        at_lo = (at_lo & ~wrong) | viol_lo
        at_hi = (at_hi & ~wrong) | viol_hi
    out = dual_active_set(p, q, a_r, lo_r, hi_r, start_lo=guess_lo, start_hi=guess_hi)
    if out is None:
        return None
    y_full = np.zeros(m)
    y_full[rows] = out.y
    if not certified(p, q, a, lower, upper, out.x, y_full):
        return None
    return Polished(out.x, y_full, out.active, out.rounds)


def certified(p: FloatArray, q: FloatArray, a: FloatArray, lower: FloatArray, upper: FloatArray,
              x: FloatArray, y: FloatArray) -> bool:
    """The KKT conditions at (x, y): rows within bounds (:data:`PRIMAL_TOL`), stationarity
    P x + q + Aᵀ y = 0 and multipliers of the right sign and complementary (:data:`DUAL_TOL`
    relative to max(1, |q|∞, |P x|∞))."""
    has_lo, has_hi = lower > -_NO_BOUND, upper < _NO_BOUND
    ax = a @ x
    if (has_lo & (ax < lower - PRIMAL_TOL)).any() or (has_hi & (ax > upper + PRIMAL_TOL)).any():
        return False
    px = p @ x
    scale = max(1.0, float(np.abs(q).max(initial=0.0)), float(np.abs(px).max(initial=0.0)))
    tol = DUAL_TOL * scale
    if float(np.abs(px + q + a.T @ y).max(initial=0.0)) > 1e3 * tol:
        return False
    # y > 0 only at an upper bound, y < 0 only at a lower one
    at_hi = has_hi & (ax >= upper - 1e3 * PRIMAL_TOL)
    at_lo = has_lo & (ax <= lower + 1e3 * PRIMAL_TOL)
    return not (((y > tol) & ~at_hi).any() or ((y < -tol) & ~at_lo).any())


def dual_active_set(p: FloatArray, q: FloatArray, a: FloatArray, lower: FloatArray,
                    upper: FloatArray, start_lo: FloatArray | None = None,
                    start_hi: FloatArray | None = None) -> Polished | None:
    """Goldfarb and Idnani's dual active-set method (Math. Programming 27, 1983) for a positive
    definite ``p``: from the unconstrained minimum, add the most violated row, stepping in the
    primal and dual until it is active, dropping a row whose multiplier reaches zero on the way.
    Finite, needs no feasible start and copes with dependent rows (the dual-only step). Dense
    (n ≤ a few hundred); None when the QP is infeasible or the iterations run out.

    ``start_lo``/``start_hi`` (row masks): a guess of the rows active at their lower/upper bound
    (ADMM's): the rows whose multipliers come out of the wrong sign are dropped one by one, which
    leaves a dual-feasible start, so that only the rows the guess missed cost iterations."""
    n = p.shape[0]
    has_lo, has_hi = lower > -_NO_BOUND, upper < _NO_BOUND
    live = np.any(a != 0.0, axis=1)
    lo_rows, hi_rows = np.flatnonzero(has_lo & live), np.flatnonzero(has_hi & live)
    # one-sided rows C x >= b: lower bounds as they are, upper ones negated
    c = np.vstack((a[lo_rows], -a[hi_rows]))
    b = np.concatenate((lower[lo_rows], -upper[hi_rows]))
    try:
        chol = np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        return None
    p_inv = np.linalg.inv(chol)
    p_inv = p_inv.T @ p_inv
    x = -p_inv @ q
    active: list[int] = []
    lam = np.zeros(0)
    tol = PRIMAL_TOL * 1e-2
    if start_lo is not None and start_hi is not None:
        pos_lo = np.full(a.shape[0], -1)
        pos_lo[lo_rows] = np.arange(len(lo_rows))
        pos_hi = np.full(a.shape[0], -1)
        pos_hi[hi_rows] = len(lo_rows) + np.arange(len(hi_rows))
        active = [int(i) for i in pos_lo[start_lo & (pos_lo >= 0)]] + \
                 [int(i) for i in pos_hi[start_hi & ~start_lo & (pos_hi >= 0)]]
        while active:
            big_n = c[active].T
            pn = p_inv @ big_n
            try:
                lam = np.linalg.solve(big_n.T @ pn, b[active] + pn.T @ q)
            except np.linalg.LinAlgError:
                lam = None
            if lam is None or not np.all(np.isfinite(lam)):
                active, lam = [], np.zeros(0)         # unusable guess: from scratch
                break
            worst = int(np.argmin(lam))
            if lam[worst] >= 0.0:
                x = -p_inv @ q + pn @ lam
                break
            del active[worst]
        if not active:
            lam = np.zeros(0)
    # each outer iteration makes one more row active (dropping rows on the way): a bound in the
    # planner's terms, so that a tick's cost stays bounded (None: the caller's fallback)
    for _ in range(2 * n + 20):
        s = c @ x - b
        j = int(np.argmin(s)) if len(s) else -1
        if j < 0 or s[j] >= -tol:
            y = np.zeros(a.shape[0])
            k_lo = len(lo_rows)
            for idx, mult in zip(active, lam, strict=True):
                if idx < k_lo:
                    y[lo_rows[idx]] -= mult            # OSQP's sign: y < 0 at a lower bound
                else:
                    y[hi_rows[idx - k_lo]] += mult
            return Polished(x, y, len(active), 0)
        n_j = c[j]
        lam_j = 0.0
        for _inner in range(n + 2):
            if active:
                big_n = c[active].T                     # (n, |A|)
                pn = p_inv @ big_n
                try:
                    r = np.linalg.solve(big_n.T @ pn, pn.T @ n_j)
                except np.linalg.LinAlgError:
                    return None
                z = p_inv @ n_j - pn @ r
            else:
                r = np.zeros(0)
                z = p_inv @ n_j
            pos = r > 1e-12
            t1, drop = np.inf, -1
            if pos.any():
                ratios = np.where(pos, lam / np.where(pos, r, 1.0), np.inf)
                drop = int(np.argmin(ratios))
                t1 = float(ratios[drop])
            zn = float(z @ n_j)
            s_j = float(n_j @ x - b[j])
            t2 = -s_j / zn if zn > 1e-14 else np.inf
            if not (np.isfinite(t1) or np.isfinite(t2)):
                return None                             # no step: the QP is infeasible
            t = min(t1, t2)
            if np.isfinite(t2):
                x = x + t * z
            lam = lam - t * r
            lam_j += t
            if t2 <= t1:
                active.append(j)
                lam = np.append(lam, lam_j)
                break
            del active[drop]
            lam = np.delete(lam, drop)
        else:
            return None
    return None


def feasible(a: FloatArray, lower: FloatArray, upper: FloatArray, x: FloatArray,
             tol: float = PRIMAL_TOL) -> bool:
    """Whether ``x`` satisfies l ≤ A x ≤ u within ``tol`` on every bounded row."""
    ax = a @ x
    return bool(np.all((ax >= lower - tol) | (lower <= -_NO_BOUND))
                and np.all((ax <= upper + tol) | (upper >= _NO_BOUND)))

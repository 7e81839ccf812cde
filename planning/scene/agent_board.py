"""Other drones' states shared between planners: the wire format and the board that keeps them fresh.

The planners of one ground station share :class:`~groundstation.planning.scene.obstacles.AgentState` in
memory through an
:class:`AgentBoard`; ground stations (one laptop per group of drones) exchange the same states over
ZeroMQ publish/subscribe (groundstation/station/agent_exchange.py) encoded with :func:`encode_agent_state`.
Every state is stamped on the sender's clock, so the stations must share a time base (the mocap
clock, or NTP/PTP-synchronised wall clocks): ``max_future_s`` is the skew tolerated.

This module is pure: no sockets, threads, files or wall clock. Time is always passed in as ``now_s``
[s] on the same clock as the stamps.

Wire format (version 1), little-endian, no padding, 238 + n bytes for an n-byte name::

    offset      size      type        field
    0           4         bytes       magic b"CFAG"
    4           1         uint8       version = 1
    5           1         uint8       n = name length in bytes, 1..32
    6           n         UTF-8       name (the agent's unique id, e.g. "cf3")
    6+n         8         float64     stamp_s [s], sender's clock
    14+n        3×8       float64     position P [m], world frame G (z up)
    38+n        3×8       float64     velocity V [m/s], world frame G
    62+n        21×8      float64     upper triangle, row-major, of the 6×6 covariance of [P; V]
                                      [m², m²/s, m²/s²]: (0,0), (0,1), …, (0,5), (1,1), …, (5,5)
    230+n       8         float64     half_size_m l_oa [m] (half the motor-to-motor diagonal)

Every float must be finite; the covariance must be symmetric positive semi-definite (only the
upper triangle travels, so the decoded one is exactly symmetric) and the half size > 0.
:func:`decode_agent_state` raises :class:`AgentMessageError` naming the problem and what was
expected; :meth:`AgentBoard.offer_bytes` turns that into a counted, human-readable rejection so
that nothing a peer sends can raise in the control loop.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from groundstation.planning.scene.agent_prediction import AgentPrediction, predict_agents
from groundstation.planning.scene.obstacles import SF_CONSTRAINT, SF_COST, AgentState

MAGIC = b"CFAG"
VERSION = 1
MAX_NAME_BYTES = 32

_HEADER = struct.Struct("<4sBB")
#: stamp (1) + position (3) + velocity (3) + covariance upper triangle (21) + half size (1)
_BODY = struct.Struct("<29d")
_TRIU = np.triu_indices(6)   # row-major order: (0,0), (0,1), ..., (0,5), (1,1), ...
#: (field name, first index in the body, count, unit) — for the "which field is not finite" message
_FIELDS = (("stamp_s", 0, 1, "s"), ("position", 1, 3, "m"), ("velocity", 4, 3, "m/s"),
           ("covariance", 7, 21, "m², m²/s or m²/s²"), ("half_size_m", 28, 1, "m"))

#: Shortest possible message: a one-byte name.
MIN_MESSAGE_BYTES = _HEADER.size + 1 + _BODY.size
#: Longest possible message: a 32-byte name.
MAX_MESSAGE_BYTES = _HEADER.size + MAX_NAME_BYTES + _BODY.size

#: Reasons counted in :attr:`AgentBoard.rejected`.
REJECTION_REASONS = ("future", "stale", "out_of_order", "malformed", "implausible")
#: Plausibility bounds on a shared state: a lab is not 10 km wide, a Crazyflie does not fly at
#: 100 m/s, and a position std of 100 m is no estimate. Finite values beyond them (a peer's bug)
#: would overflow the prediction; they are refused on arrival.
MAX_ABS_POSITION_M = 1e4
MAX_ABS_VELOCITY_MPS = 1e2
MAX_VARIANCE = 1e4


class AgentMessageError(ValueError):
    """An agent message that cannot be decoded (or a state that cannot be encoded)."""


def _name_bytes(name: str) -> bytes:
    try:
        raw = name.encode("utf-8")
    except (AttributeError, UnicodeEncodeError) as exc:
        raise AgentMessageError(f"bad name {name!r}: must be a str encodable as UTF-8 ({exc})") from exc
    if not 1 <= len(raw) <= MAX_NAME_BYTES:
        raise AgentMessageError(f"bad name {name!r}: {len(raw)} bytes of UTF-8, expected 1..{MAX_NAME_BYTES}")
    return raw


def encode_agent_state(state: AgentState) -> bytes:
    """``state`` in the version-1 wire format of the module docstring (238 + len(name) bytes).

    Raises :class:`AgentMessageError` if the name is empty or longer than 32 UTF-8 bytes; every
    other field was already validated by :class:`AgentState`."""
    raw = _name_bytes(state.name)
    cov = np.asarray(state.covariance, float)
    body = _BODY.pack(float(state.stamp_s), *np.asarray(state.position, float).tolist(),
                      *np.asarray(state.velocity, float).tolist(), *cov[_TRIU].tolist(),
                      float(state.half_size_m))
    return _HEADER.pack(MAGIC, VERSION, len(raw)) + raw + body


def decode_agent_state(data: bytes) -> AgentState:
    """Inverse of :func:`encode_agent_state`. Raises :class:`AgentMessageError` (never anything
    else) naming the problem: wrong length, bad magic, unknown version, bad name, a non-finite
    number (which field and element) or a state :class:`AgentState` refuses (covariance not PSD,
    half size <= 0)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise AgentMessageError(f"agent message must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < _HEADER.size:
        raise AgentMessageError(f"agent message length {len(data)} bytes is too short for the "
                                f"{_HEADER.size}-byte header, expected "
                                f"{MIN_MESSAGE_BYTES}..{MAX_MESSAGE_BYTES}")
    magic, version, n = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise AgentMessageError(f"agent message has bad magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise AgentMessageError(f"agent message has unknown version {version}, expected {VERSION}")
    if not 1 <= n <= MAX_NAME_BYTES:
        raise AgentMessageError(f"agent message has bad name length {n} bytes, expected 1..{MAX_NAME_BYTES}")
    expected = _HEADER.size + n + _BODY.size
    if len(data) != expected:
        raise AgentMessageError(f"agent message length {len(data)} bytes is wrong, expected {expected} "
                                f"for a {n}-byte name")
    try:
        name = data[_HEADER.size:_HEADER.size + n].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise AgentMessageError(f"agent message has bad name: not valid UTF-8 ({exc.reason} at byte "
                                f"{exc.start})") from exc
    values = _BODY.unpack_from(data, _HEADER.size + n)
    for field_name, start, count, unit in _FIELDS:
        for k in range(count):
            v = values[start + k]
            if math.isfinite(v):
                continue
            if field_name == "covariance":
                where = f"covariance[{_TRIU[0][k]}][{_TRIU[1][k]}] (upper-triangle entry {k})"
            elif count > 1:
                where = f"{field_name}[{k}]"
            else:
                where = field_name
            raise AgentMessageError(f"agent {name!r} message has non-finite {where} = {v!r}, expected a "
                                    f"finite number [{unit}]")
    cov = np.empty((6, 6))
    cov[_TRIU] = values[7:28]
    cov[(_TRIU[1], _TRIU[0])] = values[7:28]
    try:
        # huge finite values (1e300) can overflow inside the PSD test: that is the sender's
        # problem, reported as a rejection rather than a warning or a LinAlgError in the loop
        with np.errstate(all="ignore"):
            return AgentState(name, values[1:4], values[4:7], cov, values[0], values[28])
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        # AgentState's own checks (covariance symmetric PSD, half size > 0) raise ValueError
        raise AgentMessageError(f"agent {name!r} message rejected: {exc}") from exc


@dataclass(frozen=True)
class AgentBoardConfig:
    """``max_age_s`` [s]: a state older than this is stale (refused on arrival, forgotten later);
    ``max_future_s`` [s]: how far ahead of ``now_s`` a stamp may be (clock skew between stations)."""

    max_age_s: float = 0.3
    max_future_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("max_age_s", "max_future_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"agent board {name} must be a positive finite number of seconds, got {v!r}")


def _check_now(now_s: float) -> float:
    # ``now_s`` is the station's own clock, not peer input: a NaN here would make every age
    # comparison False and accept everything, so it is a programming error and raises.
    if isinstance(now_s, bool) or not (isinstance(now_s, (int, float)) and math.isfinite(now_s)):
        raise ValueError(f"now_s must be a finite number of seconds, got {now_s!r}")
    return float(now_s)


class AgentBoard:
    """Latest state per agent name, fresh ones only. Not thread-safe (one loop owns it).

    Counters: ``accepted`` states stored, ``expired`` states forgotten for age, ``rejected[reason]``
    for each of :data:`REJECTION_REASONS`; ``last_reason`` / ``last_rejection`` the most recent
    rejection's reason key and human-readable message (naming the agent and the value)."""

    def __init__(self, config: AgentBoardConfig | None = None) -> None:
        self.config = config or AgentBoardConfig()
        self.listeners: list = []
        """Called as ``listener(state, now_s)`` for every accepted state (a planner worker's copy
        of the board is fed this way)."""
        self._states: dict[str, AgentState] = {}
        self.accepted = 0
        self.expired = 0
        self.rejected: dict[str, int] = dict.fromkeys(REJECTION_REASONS, 0)
        self.last_reason: str | None = None
        self.last_rejection = ""

    def _reject(self, reason: str, message: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_reason = reason
        self.last_rejection = message
        return False

    def note_malformed(self, message: str) -> None:
        """Count a message that never became a state (undecodable, or a bad transport frame)."""
        self._reject("malformed", message)

    def offer(self, state: AgentState, now_s: float) -> bool:
        """Store ``state`` if it is plausible at ``now_s`` [s]; False (counted, reason recorded) if
        its stamp is more than ``max_future_s`` ahead ("future"), more than ``max_age_s`` old ("stale")
        or not newer than the stored state of the same name ("out_of_order")."""
        now = _check_now(now_s)
        c = self.config
        age = now - state.stamp_s
        if -age > c.max_future_s:
            return self._reject("future", f"agent {state.name!r}: stamp {state.stamp_s:.3f} s is "
                                          f"{-age:.3f} s ahead of now {now:.3f} s, at most "
                                          f"{c.max_future_s} s allowed")
        if age > c.max_age_s:
            return self._reject("stale", f"agent {state.name!r}: stamp {state.stamp_s:.3f} s is {age:.3f} s "
                                         f"old at {now:.3f} s, at most {c.max_age_s} s allowed")
        p, v, cov = np.asarray(state.position), np.asarray(state.velocity), np.asarray(state.covariance)
        if (np.abs(p).max() > MAX_ABS_POSITION_M or np.abs(v).max() > MAX_ABS_VELOCITY_MPS
                or np.diag(cov).max() > MAX_VARIANCE):
            return self._reject("implausible", f"agent {state.name!r}: position {p.tolist()} m, velocity "
                                               f"{v.tolist()} m/s or variance {np.max(np.diag(cov)):.3g} "
                                               f"beyond |P| <= {MAX_ABS_POSITION_M:g} m, |V| <= "
                                               f"{MAX_ABS_VELOCITY_MPS:g} m/s, variance <= {MAX_VARIANCE:g}")
        stored = self._states.get(state.name)
        if stored is not None and state.stamp_s <= stored.stamp_s:
            return self._reject("out_of_order", f"agent {state.name!r}: stamp {state.stamp_s:.3f} s is not "
                                                f"newer than the stored {stored.stamp_s:.3f} s")
        self._states[state.name] = state
        self.accepted += 1
        for listener in self.listeners:
            listener(state, now)
        return True

    def offer_bytes(self, data: bytes, now_s: float) -> bool:
        """:func:`decode_agent_state` then :meth:`offer`. A decode error counts as "malformed" and
        returns False; never raises on any ``data`` (only on a non-finite ``now_s``)."""
        _check_now(now_s)
        try:
            state = decode_agent_state(data)
        except AgentMessageError as exc:
            self.note_malformed(f"malformed agent message: {exc}")
            return False
        return self.offer(state, now_s)

    def agents(self, now_s: float, exclude: str | None = None) -> list[AgentState]:
        """Fresh states (age <= ``max_age_s``) sorted by name, without ``exclude`` (the asking
        drone itself). Stale states are forgotten here and counted in ``expired``."""
        now = _check_now(now_s)
        stale = [name for name, s in self._states.items() if now - s.stamp_s > self.config.max_age_s]
        for name in stale:
            del self._states[name]
        self.expired += len(stale)
        return [self._states[name] for name in sorted(self._states) if name != exclude]

    def predictions(self, now_s: float, exclude: str | None, sample_time_s: float, horizon: int,
                    self_radius_m: float, sf_con: float = SF_CONSTRAINT,
                    sf_cost: float = SF_COST, nearest_to: np.ndarray | None = None,
                    limit: int | None = None,
                    velocity_memory_s: float | None = None) -> list[AgentPrediction]:
        """The fresh agents' constant-velocity predictions over ``horizon`` samples of
        ``sample_time_s`` [s], index 0 brought forward to ``now_s`` by each message's age, sorted by
        name (the MPC's slot filling then does not depend on arrival order). A stamp slightly ahead
        of now (within ``max_future_s``) is used as is: AgentPrediction only predicts forward.

        With ``nearest_to`` (a position [m]) and ``limit``, only the ``limit`` agents nearest to it
        now are predicted, nearest first: a planner has slots for so many, and predicting the
        others would be work thrown away. ``velocity_memory_s``: how the uncertainty grows
        (groundstation.planning.scene.obstacles.velocity_growth; None: (6.21) as printed)."""
        now = _check_now(now_s)
        states = self.agents(now, exclude)
        if nearest_to is not None and limit is not None and len(states) > limit:
            here = np.asarray(nearest_to, float)
            # each agent's squared distance now (brought forward by its age), all in one numpy pass:
            # the same numbers as one sum per agent (elementwise, then a 3-term sum per row)
            ages_now = np.maximum(np.array([now - s.stamp_s for s in states], float), 0.0)
            p_now = np.array([s.position for s in states], float) \
                + ages_now[:, None] * np.array([s.velocity for s in states], float)
            d2 = ((p_now - here) ** 2).sum(axis=1).tolist()
            order = sorted(range(len(states)), key=d2.__getitem__)   # stable, as sorted by the key
            states = [states[j] for j in order[:limit]]
        ages = [now - s.stamp_s for s in states]
        try:
            preds = predict_agents(states, ages, sample_time_s, horizon, self_radius_m, sf_con, sf_cost,
                                   velocity_memory_s)
            errors = ["not finite over the horizon"] * len(states)
        except (ValueError, ArithmeticError):
            # the batch failed as a whole (a LAPACK error on a non-finite matrix): one by one, so
            # that one peer's bad state does not take the other agents (or the loop) with it
            preds, errors = [], []
            for s, age in zip(states, ages, strict=True):
                try:
                    preds.append(AgentPrediction.from_state(s, sample_time_s, horizon, self_radius_m,
                                                            sf_con, sf_cost, age_s=age,
                                                            velocity_memory_s=velocity_memory_s))
                    errors.append("")
                except (ValueError, ArithmeticError) as exc:
                    preds.append(None)
                    errors.append(str(exc))
        out = []
        for s, pred, error in zip(states, preds, errors, strict=True):
            if pred is None:
                del self._states[s.name]
                self._reject("implausible", f"agent {s.name!r}: no usable prediction: {error}")
            else:
                out.append(pred)
        return out

    def stored_states(self) -> list[AgentState]:
        """Every stored state, fresh or not yet expired, in the order they were first stored (a
        copy of the board's contents; nothing is expired here, unlike :meth:`agents`)."""
        return list(self._states.values())

    def __len__(self) -> int:
        """Number of stored states, fresh or not yet expired."""
        return len(self._states)

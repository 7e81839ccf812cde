"""Agent wire format (encode/decode and every rejection) and the AgentBoard's freshness rules."""

from __future__ import annotations

import contextlib
import math
import struct

import numpy as np
import pytest

from groundstation.planning.scene.agent_board import (
    MAX_MESSAGE_BYTES,
    MIN_MESSAGE_BYTES,
    AgentBoard,
    AgentBoardConfig,
    AgentMessageError,
    decode_agent_state,
    encode_agent_state,
)
from groundstation.planning.scene.obstacles import AgentState

# offsets in the version-1 layout (module docstring): header 6 bytes, then the name
_STAMP, _POS, _VEL, _COV = 0, 8, 32, 56


def _cov(seed: int = 0) -> np.ndarray:
    """A generic (dense, positive definite) 6×6 covariance so that every triangle entry matters."""
    a = np.random.default_rng(seed).normal(size=(6, 6)) * 0.05
    return a @ a.T + 1e-4 * np.eye(6)


def _state(name: str = "cf1", stamp_s: float = 10.0, position=(1.0, -2.0, 0.5), velocity=(0.3, 0.0, -0.1),
           cov: np.ndarray | None = None, half_size_m: float = 0.046) -> AgentState:
    return AgentState(name, position, velocity, _cov() if cov is None else cov, stamp_s, half_size_m)


def assert_same_state(a: AgentState, b: AgentState) -> None:
    # AgentState holds numpy arrays, so dataclass == would be ambiguous: compare field by field
    assert a.name == b.name
    assert a.stamp_s == b.stamp_s
    assert a.half_size_m == b.half_size_m
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.velocity, b.velocity)
    np.testing.assert_array_equal(a.covariance, b.covariance)


def _patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, value)
    return bytes(out)


def _body_offset(name: str) -> int:
    return 6 + len(name.encode())


# ----------------------------------------------------------------------------------- wire format
@pytest.mark.parametrize("name", ["cf1", "x", "drone_ü_Ω", "a" * 32])
def test_round_trip_is_exact(name: str) -> None:
    s = _state(name=name, stamp_s=1234.56789, half_size_m=0.07)
    data = encode_agent_state(s)
    assert data[:4] == b"CFAG" and data[4] == 1 and data[5] == len(name.encode())
    assert len(data) == 238 + len(name.encode())
    assert MIN_MESSAGE_BYTES <= len(data) <= MAX_MESSAGE_BYTES
    assert_same_state(decode_agent_state(data), s)
    assert_same_state(decode_agent_state(bytearray(data)), s)
    assert_same_state(decode_agent_state(memoryview(data)), s)


def test_layout_is_little_endian_and_documented() -> None:
    s = _state(name="ab", stamp_s=2.5, position=(1.0, 2.0, 3.0), velocity=(4.0, 5.0, 6.0), half_size_m=0.05)
    data = encode_agent_state(s)
    o = _body_offset("ab")
    assert data[6:8] == b"ab"
    assert struct.unpack_from("<d", data, o + _STAMP) == (2.5,)
    assert struct.unpack_from("<3d", data, o + _POS) == (1.0, 2.0, 3.0)
    assert struct.unpack_from("<3d", data, o + _VEL) == (4.0, 5.0, 6.0)
    triu = struct.unpack_from("<21d", data, o + _COV)
    assert triu[0] == s.covariance[0, 0] and triu[1] == s.covariance[0, 1] and triu[6] == s.covariance[1, 1]
    assert triu[20] == s.covariance[5, 5]
    assert struct.unpack_from("<d", data, o + 224) == (0.05,)


def test_encode_rejects_names_that_do_not_fit() -> None:
    with pytest.raises(AgentMessageError, match="name"):
        encode_agent_state(_state(name=""))
    with pytest.raises(AgentMessageError, match=r"name.*expected 1\.\.32"):
        encode_agent_state(_state(name="é" * 17))   # 34 bytes of UTF-8


def _reject(data, *patterns: str) -> str:
    with pytest.raises(AgentMessageError) as info:
        decode_agent_state(data)
    message = str(info.value)
    for p in patterns:
        assert p in message, f"{p!r} not in {message!r}"
    return message


GOOD = encode_agent_state(_state())
BODY = _body_offset("cf1")


@pytest.mark.parametrize("cut", [0, 3, 6, 9, len(GOOD) - 1])
def test_truncated_message_is_a_length_error(cut: int) -> None:
    _reject(GOOD[:cut], "length", "expected")


def test_extra_bytes_are_a_length_error() -> None:
    _reject(GOOD + b"\0", "length", f"expected {len(GOOD)}")


def test_bad_magic() -> None:
    _reject(b"CFAX" + GOOD[4:], "magic", "expected b'CFAG'")


def test_unknown_version() -> None:
    _reject(GOOD[:4] + bytes([2]) + GOOD[5:], "version 2", "expected 1")


def test_forty_byte_name_is_rejected() -> None:
    name = b"n" * 40
    data = b"CFAG" + bytes([1, 40]) + name + GOOD[BODY:]
    _reject(data, "name length 40", "expected 1..32")


def test_empty_name_is_rejected() -> None:
    _reject(b"CFAG" + bytes([1, 0]) + GOOD[BODY:], "name length 0")


def test_name_not_utf8_is_rejected() -> None:
    _reject(b"CFAG" + bytes([1, 3]) + b"\xff\xfe\x00" + GOOD[BODY:], "name", "UTF-8")


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_position_names_the_field(value: float) -> None:
    _reject(_patch(GOOD, BODY + _POS + 8, "<d", value), "position[1]", "finite", "cf1")


def test_nan_stamp_names_the_field() -> None:
    _reject(_patch(GOOD, BODY + _STAMP, "<d", math.nan), "stamp_s", "finite")


def test_nan_velocity_names_the_field() -> None:
    _reject(_patch(GOOD, BODY + _VEL + 16, "<d", math.nan), "velocity[2]")


def test_nan_in_covariance_names_row_and_column() -> None:
    # upper-triangle entry 7 is (1, 2): row 0 holds entries 0..5, row 1 starts at 6 with (1, 1)
    _reject(_patch(GOOD, BODY + _COV + 7 * 8, "<d", math.nan), "covariance[1][2]", "finite")


def test_nan_half_size_names_the_field() -> None:
    _reject(_patch(GOOD, BODY + 224, "<d", math.nan), "half_size_m")


def test_non_psd_covariance_is_an_agent_message_error() -> None:
    # a negative variance of P_x: symmetric but not PSD; AgentState's ValueError must come out wrapped
    msg = _reject(_patch(GOOD, BODY + _COV, "<d", -1.0), "covariance", "PSD")
    assert "cf1" in msg


def test_non_positive_half_size_is_an_agent_message_error() -> None:
    _reject(_patch(GOOD, BODY + 224, "<d", 0.0), "half size")


def test_non_bytes_is_an_agent_message_error() -> None:
    _reject("CFAG", "bytes")          # type: ignore[arg-type]


def test_decode_never_raises_anything_else_on_random_bytes() -> None:
    rng = np.random.default_rng(7)
    for _ in range(500):
        n = int(rng.integers(0, 300))
        if rng.random() < 0.7:   # a valid header and length, so the numbers and the PSD test get hit
            n = int(rng.integers(239, 271))
        data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if n >= 239 and rng.random() < 0.9:
            data[0:6] = b"CFAG" + bytes([1, n - 238])
        with contextlib.suppress(AgentMessageError):   # anything else escaping fails the test
            decode_agent_state(bytes(data))


# ----------------------------------------------------------------------------------- board
def test_fresh_state_is_returned_and_excluded_by_its_own_name() -> None:
    board = AgentBoard()
    assert board.offer(_state("cf2", stamp_s=10.0), now_s=10.05)
    assert board.offer(_state("cf1", stamp_s=10.0), now_s=10.05)
    assert board.accepted == 2
    assert [a.name for a in board.agents(10.1)] == ["cf1", "cf2"]       # sorted by name
    assert [a.name for a in board.agents(10.1, exclude="cf1")] == ["cf2"]
    assert board.rejected == {"future": 0, "stale": 0, "out_of_order": 0, "malformed": 0, "implausible": 0}


def test_future_stamp_is_rejected() -> None:
    board = AgentBoard(AgentBoardConfig(max_future_s=0.05))
    assert board.offer(_state(stamp_s=10.04), now_s=10.0)               # within the skew allowance
    assert not board.offer(_state("cf9", stamp_s=10.2), now_s=10.0)
    assert board.rejected["future"] == 1
    assert board.last_reason == "future"
    assert "cf9" in board.last_rejection and "10.200" in board.last_rejection
    assert "ahead" in board.last_rejection
    assert [a.name for a in board.agents(10.0)] == ["cf1"]


def test_stale_state_is_rejected() -> None:
    board = AgentBoard(AgentBoardConfig(max_age_s=0.3))
    assert not board.offer(_state(stamp_s=10.0), now_s=10.31)
    assert board.rejected["stale"] == 1 and board.last_reason == "stale"
    assert "cf1" in board.last_rejection and "old" in board.last_rejection
    assert board.agents(10.31) == []


def test_out_of_order_and_duplicate_are_rejected() -> None:
    board = AgentBoard()
    assert board.offer(_state(stamp_s=10.1), now_s=10.1)
    assert not board.offer(_state(stamp_s=10.05), now_s=10.12)
    assert not board.offer(_state(stamp_s=10.1), now_s=10.12)           # same stamp: not newer
    assert board.rejected["out_of_order"] == 2 and board.last_reason == "out_of_order"
    assert "cf1" in board.last_rejection and "not newer" in board.last_rejection
    assert board.agents(10.12)[0].stamp_s == 10.1
    assert board.offer(_state(stamp_s=10.15, position=(5.0, 5.0, 1.0)), now_s=10.15)
    np.testing.assert_array_equal(board.agents(10.15)[0].position, [5.0, 5.0, 1.0])


def test_states_expire_after_max_age() -> None:
    board = AgentBoard(AgentBoardConfig(max_age_s=0.3))
    assert board.offer(_state("cf1", stamp_s=10.0), now_s=10.0)
    assert board.offer(_state("cf2", stamp_s=10.2), now_s=10.2)
    assert [a.name for a in board.agents(10.29)] == ["cf1", "cf2"]      # age 0.29 s: still fresh
    assert board.expired == 0
    assert [a.name for a in board.agents(10.31)] == ["cf2"]
    assert board.expired == 1 and len(board) == 1
    assert board.agents(10.6) == [] and board.expired == 2 and len(board) == 0
    # forgotten, so an older stamp of cf1 is no longer "out of order" (only fresh or not)
    assert board.offer(_state("cf1", stamp_s=10.5), now_s=10.6)


def test_stored_states_are_every_held_state_in_arrival_order_and_a_copy() -> None:
    """What a planner worker's mirror of the board is seeded with: every stored state, fresh or
    not yet expired, without expiring any (unlike ``agents``)."""
    board = AgentBoard(AgentBoardConfig(max_age_s=0.3))
    assert board.stored_states() == []
    assert board.offer(_state("cf2", stamp_s=10.0), now_s=10.0)
    assert board.offer(_state("cf1", stamp_s=10.2), now_s=10.2)
    assert board.offer(_state("cf2", stamp_s=10.25), now_s=10.25)          # replaces cf2, keeps its place
    held = board.stored_states()
    assert [(a.name, a.stamp_s) for a in held] == [("cf2", 10.25), ("cf1", 10.2)]
    held.clear()
    assert len(board) == 2 and board.expired == 0
    # stale at 10.6 but not yet expired (only agents() expires): still held
    assert [a.name for a in board.stored_states()] == ["cf2", "cf1"]
    assert board.agents(10.6) == [] and board.stored_states() == []


def test_offer_bytes_counts_malformed_and_never_raises() -> None:
    board = AgentBoard()
    assert board.offer_bytes(encode_agent_state(_state(stamp_s=1.0)), now_s=1.0)
    for junk in (b"", b"garbage", GOOD[:-1], _patch(GOOD, BODY + _POS, "<d", math.nan), b"\0" * 1000):
        assert not board.offer_bytes(junk, now_s=1.0)
    assert not board.offer_bytes(None, now_s=1.0)                       # type: ignore[arg-type]
    assert board.rejected["malformed"] == 6 and board.last_reason == "malformed"
    assert board.last_rejection.startswith("malformed agent message:") and "bytes" in board.last_rejection
    assert board.accepted == 1


def test_offer_bytes_applies_the_freshness_rules() -> None:
    board = AgentBoard()
    assert not board.offer_bytes(encode_agent_state(_state(stamp_s=20.0)), now_s=10.0)
    assert board.rejected["future"] == 1


def test_non_finite_now_is_a_programming_error() -> None:
    board = AgentBoard()
    with pytest.raises(ValueError, match="now_s"):
        board.offer(_state(), now_s=math.nan)
    with pytest.raises(ValueError, match="now_s"):
        board.agents(math.inf)


def test_predictions_bring_the_position_forward_by_the_message_age() -> None:
    board = AgentBoard()
    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-2, 1e-2, 1e-2])
    assert board.offer(_state("cf2", stamp_s=5.0, position=(0.0, 0.0, 1.0), velocity=(1.0, 0.0, 0.0),
                              cov=cov), now_s=5.0)
    assert board.offer(_state("cf1", stamp_s=5.1, position=(3.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0),
                              cov=cov), now_s=5.1)
    assert board.offer(_state("me", stamp_s=5.1), now_s=5.1)
    horizon, ts = 10, 0.05
    preds = board.predictions(5.1, "me", sample_time_s=ts, horizon=horizon, self_radius_m=0.046)
    assert len(preds) == 2
    still, moving = preds                                               # sorted by name: cf1, cf2
    np.testing.assert_allclose(still.positions[0], [3.0, 0.0, 1.0])
    for p in preds:
        assert p.positions.shape == (horizon + 1, 3)
        assert p.constraint_radii.shape == (horizon + 1,) and p.cost_radii.shape == (horizon + 1,)
    # cf2: 1 m/s for 0.1 s of message age, then ts per row
    np.testing.assert_allclose(moving.positions[0], [0.1, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(moving.positions[:, 0], 0.1 + ts * np.arange(horizon + 1), atol=1e-12)
    # the older message's uncertainty grew with its age: larger radius at index 0
    assert moving.constraint_radii[0] > still.constraint_radii[0]
    assert np.all(moving.cost_radii >= moving.constraint_radii)


def test_predictions_drop_stale_agents() -> None:
    board = AgentBoard()
    assert board.offer(_state(stamp_s=0.0), now_s=0.0)
    assert board.predictions(1.0, None, 0.05, 5, 0.046) == []
    assert board.expired == 1


@pytest.mark.parametrize("kwargs", [{"max_age_s": 0.0}, {"max_age_s": -1.0}, {"max_age_s": math.nan},
                                    {"max_age_s": math.inf}, {"max_future_s": 0.0},
                                    {"max_future_s": math.nan}, {"max_future_s": "0.1"}, {"max_age_s": True}])
def test_bad_config_is_rejected(kwargs: dict) -> None:
    field = next(iter(kwargs))
    with pytest.raises(ValueError, match=f"{field} must be a positive finite number"):
        AgentBoardConfig(**kwargs)


def test_config_is_frozen() -> None:
    c = AgentBoardConfig()
    assert (c.max_age_s, c.max_future_s) == (0.3, 0.05)
    with pytest.raises(AttributeError):
        c.max_age_s = 1.0                                               # type: ignore[misc]


def test_finite_but_absurd_states_are_refused_and_never_break_the_predictions():
    """Found in review: a 1e308 position passed decoding and then made predictions() raise for
    every agent. It is now refused on arrival, and a prediction that still fails drops only its agent."""
    from groundstation.planning.scene.agent_board import AgentBoard, encode_agent_state
    from groundstation.planning.scene.obstacles import AgentState

    board = AgentBoard()
    cov = np.eye(6) * 1e-4
    good = AgentState("good", (1.0, 0.0, 1.0), (0.0, 0.0, 0.0), cov, 10.0)
    huge = AgentState("huge", (1e308, 0.0, 1.0), (1e308, 0.0, 0.0), cov, 10.0)
    assert board.offer(good, 10.0)
    assert not board.offer_bytes(encode_agent_state(huge), 10.0)
    assert board.rejected["implausible"] == 1 and "huge" in board.last_rejection
    preds = board.predictions(10.0, None, 0.1, 20, 0.05)
    assert len(preds) == 1 and np.allclose(preds[0].positions[0], (1.0, 0.0, 1.0))

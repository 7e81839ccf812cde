"""control/math/frozen_records.py: the one-update ``__init__`` of the per-tick frozen records gives
the records the dataclass's own ``__init__`` gives, checks included, and they stay frozen."""

from __future__ import annotations

import dataclasses
import math
import pickle

import pytest

from groundstation.control.math.frozen_records import fast_init
from groundstation.control.position.command_conversion import AttitudeCommand
from groundstation.core.pipeline_outputs import TickOutput


@dataclasses.dataclass(frozen=True)
class _Plain:
    a: float
    b: tuple[float, float] = (1.0, 2.0)
    c: str = "x"

    def __post_init__(self) -> None:
        if not math.isfinite(self.a):
            raise ValueError(f"a must be finite, got {self.a!r}")


@fast_init
@dataclasses.dataclass(frozen=True)
class _Fast:
    a: float
    b: tuple[float, float] = (1.0, 2.0)
    c: str = "x"

    def __post_init__(self) -> None:
        if not math.isfinite(self.a):
            raise ValueError(f"a must be finite, got {self.a!r}")


def test_fast_record_holds_what_the_dataclass_holds_and_stays_frozen():
    for args, kwargs in (((0.5,), {}), ((0.5, (3.0, 4.0)), {"c": "y"}), ((), {"a": 2.0, "c": "z"})):
        fast, plain = _Fast(*args, **kwargs), _Plain(*args, **kwargs)
        assert dataclasses.astuple(fast) == dataclasses.astuple(plain)
        assert repr(fast) == repr(plain).replace("_Plain", "_Fast")
        assert hash(fast) == hash(plain)
    r = _Fast(0.5)
    assert r == _Fast(0.5) and r != _Fast(0.6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.a = 1.0                                       # type: ignore[misc]
    assert dataclasses.replace(r, c="q") == _Fast(0.5, c="q")
    assert pickle.loads(pickle.dumps(r)) == r
    with pytest.raises(ValueError, match="a must be finite"):
        _Fast(math.nan)                                 # __post_init__ still runs
    with pytest.raises(TypeError):
        _Fast()                                         # a required field is still required


def test_per_tick_records_keep_their_checks():
    with pytest.raises(ValueError, match="roll_deg"):
        AttitudeCommand(math.nan, 0.0, 0.0, 100)
    out = TickOutput(1.0, None, None, thrust_n=0.3)     # type: ignore[arg-type]
    assert (out.t, out.thrust_n, out.sliding, out.error) == (1.0, 0.3, (0.0, 0.0, 0.0), "")


def test_fields_it_cannot_fill_are_refused():
    with pytest.raises(TypeError, match="not a plain field"):
        @fast_init
        @dataclasses.dataclass(frozen=True)
        class _Factory:
            items: list = dataclasses.field(default_factory=list)
    with pytest.raises(TypeError, match="not a frozen dataclass"):
        @fast_init
        @dataclasses.dataclass
        class _Mutable:
            a: float = 0.0

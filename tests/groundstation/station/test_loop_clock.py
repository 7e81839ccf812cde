"""The real-time loop's clock (groundstation/station/loop_clock.py): late ticks skip the slots they
missed and still go through the event loop; an overloaded loop warns with its figures and lands the
fleet once, only while a drone flies. Every clock here is a fake one: nothing waits on the wall."""

import asyncio
import itertools

import pytest

from groundstation.config.station_config import ConfigError, parse_config
from groundstation.station.loop_clock import LoopLoad, OverloadGuard, TickClock, next_tick

PERIOD = 0.01


def test_a_tick_on_time_takes_its_slot_and_reports_its_lateness():
    clock = TickClock(100.0, PERIOD)
    assert clock.wait_s(99.995) == pytest.approx(0.005)
    start = clock.begin(100.002)
    assert start.skipped == 0 and start.lateness_s == pytest.approx(0.002)
    assert clock.due_s == pytest.approx(100.01)


def test_a_tick_late_by_several_periods_skips_to_the_current_slot():
    clock = TickClock(0.0, PERIOD)
    clock.begin(0.0)
    start = clock.begin(0.0731)                 # due at 0.01: 63 ms late
    assert start.skipped == 6 and clock.skipped == 6
    assert start.lateness_s == pytest.approx(0.0031)   # against the slot at 0.07 it took
    assert clock.due_s == pytest.approx(0.08)          # the next slot, not the ones it missed
    assert clock.wait_s(0.0731) == pytest.approx(0.0069)


def test_a_loop_behind_its_clock_still_reads_its_sockets_between_ticks():
    """The regression: late ticks used to run back to back without yielding, so no datagram was
    read until the loop caught up. Every tick here takes two periods (a fake clock): the other task
    (the sockets' readers) must run between every two ticks."""
    fake = [0.0]
    clock = TickClock(0.0, PERIOD)
    events: list[str] = []

    async def reader() -> None:
        while True:
            events.append("read")
            await asyncio.sleep(0)

    async def loop() -> None:
        task = asyncio.create_task(reader())
        await asyncio.sleep(0)
        for _ in range(20):
            await next_tick(clock, now=lambda: fake[0])
            events.append("tick")
            fake[0] += 2 * PERIOD            # the tick's work: two periods
        task.cancel()

    asyncio.run(loop())
    ticks = [i for i, e in enumerate(events) if e == "tick"]
    assert len(ticks) == 20
    assert all(b - a >= 2 and "read" in events[a:b] for a, b in itertools.pairwise(ticks))
    assert clock.skipped == 19            # each late tick skipped the one slot it overran


def _load(ran_every: int, seconds: float = 1.5, work_s: float = 0.004) -> LoopLoad:
    """Ticks on a 10 ms clock of which one in ``ran_every`` runs (the others skipped)."""
    load = LoopLoad(PERIOD)
    n = int(seconds / PERIOD)
    for k in range(ran_every, n, ran_every):
        load.note(k * PERIOD, ran_every - 1, work_s)
    return load


def test_load_figures_count_the_ticks_skipped_and_the_work():
    assert LoopLoad(PERIOD).figures() is None            # not a whole window yet
    full = _load(1).figures()
    assert full.ran_fraction == 1.0 and full.busy_fraction == pytest.approx(0.4, abs=0.01)
    half = _load(2, work_s=0.018).figures()
    assert half.ran_fraction == pytest.approx(0.5, abs=0.02)
    assert half.busy_fraction == pytest.approx(0.9, abs=0.02)
    assert _load(3).figures().ran_fraction == pytest.approx(1 / 3, abs=0.02)


def _fly(guard: OverloadGuard, fraction_of: LoopLoad, t0: float, seconds: float, flying: bool):
    out = []
    for k in range(int(seconds / 0.1)):
        out.append(guard.update(t0 + 0.1 * k, fraction_of.figures(), flying))
    return out


def test_an_overloaded_loop_lands_the_flying_fleet_once_with_the_figures():
    guard = OverloadGuard(10, PERIOD, land_fraction=0.5, land_after_s=2.0)
    starved = _load(3, work_s=0.02)             # a third of the ticks
    verdicts = _fly(guard, starved, 0.0, 5.0, flying=True)
    lands = [i for i, v in enumerate(verdicts) if v.land]
    assert lands == [20]                       # after 2.0 s under the fraction, once
    said = verdicts[20].warning
    assert "33 % of its ticks" in said and "10 drone(s)" in said and "landing the fleet" in said
    assert guard.summary()["overload_landing_t"] == pytest.approx(2.0)
    assert guard.summary()["worst_ran_fraction"] == pytest.approx(0.33, abs=0.01)


def test_overload_on_the_ground_warns_but_never_lands_and_recovery_resets_the_count():
    guard = OverloadGuard(4, PERIOD, land_fraction=0.5, land_after_s=2.0)
    starved, healthy = _load(3), _load(1)
    ground = _fly(guard, starved, 0.0, 5.0, flying=False)
    assert not any(v.land for v in ground)
    warned = [v.warning for v in ground if v.warning]
    assert len(warned) == 1 and "cannot keep its rate" in warned[0]  # rate-limited
    # in the air: 1.5 s starved, a recovered second, 1.5 s starved again: never 2 s in a row
    air = (_fly(guard, starved, 10.0, 1.5, True) + _fly(guard, healthy, 11.5, 1.0, True)
           + _fly(guard, starved, 12.5, 1.5, True))
    assert not any(v.land for v in air)


def test_land_fraction_zero_never_lands():
    guard = OverloadGuard(10, PERIOD, land_fraction=0.0)
    assert not any(v.land for v in _fly(guard, _load(4), 0.0, 10.0, flying=True))


@pytest.mark.parametrize("key, value, expected", [
    ("overload_land_fraction", 0.95, ">= 0.0 and <= 0.9"),
    ("overload_land_fraction", -0.1, ">= 0.0 and <= 0.9"),
    ("overload_land_after_s", 0.0, ">= 0.1 and <= 60.0"),
    ("overload_land_fraction", "half", "a finite number"),
])
def test_overload_settings_are_checked_at_the_configuration_edge(key, value, expected):
    with pytest.raises(ConfigError) as err:
        parse_config({"station": {key: value}, "drones": [{"name": "cf1", "uri": "sim://"}]})
    assert key in str(err.value) and expected in str(err.value)


def test_the_station_hands_the_interpreter_lock_on_within_half_a_millisecond_while_it_flies():
    """The loop shares the interpreter lock with cflib's and the recorder's threads: at Python's
    5 ms switch interval a tick got it back up to 5 ms late (bench soak, 4 drones: deadline misses
    917/min, a drone's tick p99 6 ms; at 0.5 ms: 4/min, 3 ms). Set for the flight, restored after,
    also when the flight raises."""
    import sys

    from groundstation.station.realtime_service import STATION_SWITCH_INTERVAL_S, RealtimeStation

    seen: list[float] = []

    async def inner(self, duration_s, progress):
        seen.append(sys.getswitchinterval())
        if duration_s < 0:
            raise RuntimeError("the flight failed")
        return {"ok": True}

    before = sys.getswitchinterval()
    station = RealtimeStation.__new__(RealtimeStation)       # the wrapper only: no sockets here
    original = RealtimeStation._run
    RealtimeStation._run = inner
    try:
        assert asyncio.run(station.run(1.0)) == {"ok": True}
        with pytest.raises(RuntimeError):
            asyncio.run(station.run(-1.0))
    finally:
        RealtimeStation._run = original
    assert seen == [STATION_SWITCH_INTERVAL_S] * 2 and STATION_SWITCH_INTERVAL_S <= 5e-4
    assert sys.getswitchinterval() == before

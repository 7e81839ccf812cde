"""What a Crazyradio carries, and what a shared one does as it fills: the figures and the model.

Pure (no I/O, no clock, no cflib): the station's budget (``groundstation/config/station_config.py``
refuses a configuration over a radio's capacity; ``groundstation/station/radio_budget.py`` warns and
reports) and the simulated shared radio (``drivers/crazyradio/sim/shared_radio.py``) use the same
numbers.

Interface (kept small and stable)::

    PROFILES["legacy"], PROFILES["inline"]      RadioProfile: capacity_pps(links), service_time_s(links),
                                                base_rtt_ms, queue_per_link, with_capacity(pps)
    LinkDemand.of(setpoint_hz, extpose_hz, log_periods_ms, ping_hz=PING_HZ)
                                                one link's packets: uplink_pps, downlink_pps, packets_per_s
    radio_load(profile, demands) -> RadioLoad   utilisation, loss, wait_ms, rtt_ms, shares (LinkShare
                                                per link: served_pps, loss, setpoint_hz, extpose_hz,
                                                telemetry_hz, rtt_ms)
    RadioLoad.describe(), .over_capacity, .crowded (>= WARN_UTILISATION)

**How a link uses the radio.** Every radio transaction is one uplink packet (a setpoint, an external
pose, a ping, or cflib's null packet when it has nothing to send) and its acknowledgement, which
carries at most one downlink packet (a log block, a ping's echo) back. cflib polls with null packets
when the station has nothing to send, so the downlink rides on them: a link needs about
``max(uplink, downlink)`` transactions per second (:attr:`LinkDemand.packets_per_s`). The station
sends a setpoint per control tick (``station.control_rate_hz``), an external pose at
``station.extpose_rate_hz``, cflib pings every 0.1 s (``cflib/crazyflie/link_statistics.py``,
``Latency._ping_thread``), and the Crazyflie streams the station's log blocks (``drivers/crazyradio/
link.py``: IMU every 10 ms, attitude and motors every 100 ms): 100 + 50 + 10 = 160 up and
100 + 10 + 10 + 10 = 130 down, so **160 packets/s per drone**, set by the setpoints and poses (the
attitude block ran at 100 Hz before, and made it 220, set by the telemetry).

**Capacity** (:class:`RadioProfile`):

* ``legacy``: the Crazyradio's legacy USB protocol, one USB write and read per packet, which cflib
  0.1.34 speaks (``cflib/drivers/crazyradio.py``). One link: "about 400ish packets per second"
  (bitcraze/crazyflie-lib-python issue #467). Two Crazyflies on one dongle: about 100 packets/s each,
  ~30 ms mean round trip (bitcraze/crazyradio2-firmware PR #25): each switch between links re-sets
  the dongle's address (and channel) by USB control transfer (cflib's one ``_SharedRadio`` thread
  per dongle serialises the links: ``cflib/crtp/radiodriver.py``), so two or more links share
  about 200 packets/s. Users report cflib failing beyond 3-4 Crazyflies per radio
  (whoenig/uav_trajectories#2; shared/reference/libraries.md §C.4). With this station's 160
  packets/s per drone, **one drone per Crazyradio** fits (40 %), two do not (160 %).
* ``inline``: Crazyradio 2.0 firmware >= 5.1 in inline mode (the packet and its radio settings in
  one USB transfer), which cflib does not speak yet (Crazyswarm2's C++ link does). One Crazyflie:
  1274 packets/s, 3 ms ping; two: 685 each (1370), 5.7 ms; three: 456 each (1368), 8 ms: "each
  added Crazyflie shares the 1000+ pk/s radio capacity" (bitcraze/crazyradio2-firmware issue #23,
  PR #25). Eight drones of this station's fit one such radio (93 %); six are comfortable (70 %).

**The model of a shared radio** (:func:`radio_load`): one server of capacity C(n) for the n links
on the dongle (cflib's shared radio thread takes the links' packets in turn).

* utilisation ρ = Σ demand / C(n);
* below capacity every packet goes; the mean wait in the radio's queue is the M/D/1 one
  (constant service time 1/C), ``W = ρ / (2 C (1 - ρ))``, bounded by what the queues can hold:
  each link keeps at most ``queue_per_link`` packets queued or in flight (cflib's one-slot out
  queue, the shared radio's command, the packet on air; the station's own mailboxes hold one
  setpoint and one pose and drop the older, ``link.py`` OneSlotMailbox), so ``W <= n q / C``;
* beyond capacity the queues are full (W at its bound) and the excess is lost (superseded in the
  station's one-slot mailboxes; firmware log packets the radio never fetched): each link gets a
  max-min fair share of C (the shared radio serves the links in turn, and a link that needs less
  than its turn leaves the rest to the others), its uplink (setpoints, poses, pings alike) and its
  downlink (log blocks) each cut to what its share carries;
* the mean round trip (a ping and its echo) is ``base_rtt_ms + W``; ``base_rtt_ms`` is two
  transactions of one link (the ping, then the poll that fetches its echo);
* but cflib's driver polls with null packets right after every acknowledgement and relaxes only
  after 10 empty ones in a row (:func:`polls_continuously`): a link with this station's traffic
  never relaxes, so the dongle is always busy and every packet waits behind the other links'
  polls. Then the queues are full whatever the demand (``radio_load(..., polling=True)``, the
  default): the round trip is the saturated one from the start (about 10 ms for four drones on
  an inline radio, as the simulated shared radio measures too), and what the demand changes is
  the loss past the capacity. ``polling=False`` models a client that sends only what it has.

``queue_per_link`` is fitted to the measured saturated round trips (the radio full: W at its bound).
Model against measurement (ms): legacy, 2 links: 30.0 vs ~30 (PR #25); inline, 1/2/3 links: 3.8 /
5.7 / 7.7 vs 3 / 5.7 / 8 (issue #23). A link also drops for good after cflib's 100 (the station:
110) unanswered packets in a row (``link.py`` RADIO_RETRIES_BEFORE_DISCONNECT): a radio that is only
busy still answers every packet it sends, so that is radio loss (range, interference), not load.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

CFLIB_EMPTY_ACKS_BEFORE_RELAX = 10
"""cflib's radio driver polls again at once until more than this many acks in a row came back
empty, then waits up to 10 ms for a packet to send (``radiodriver.py``, ``emptyCtr > 10``)."""
PING_HZ = 10.0
"""cflib's latency pings per link [1/s]: one every 0.1 s (``cflib/crazyflie/link_statistics.py``,
``Latency._ping_thread(interval=0.1)``); each is one packet up and its echo one down."""
WARN_UTILISATION = 0.75
"""Above this utilisation a radio is crowded: the M/D/1 wait has grown to 1.5 service times and
a few percent more demand (a reconnect's TOC traffic, a parameter write) fills it. The station warns."""


def _positive(name: str, v: float) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")


def _non_negative(name: str, v: float) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class RadioProfile:
    """What one Crazyradio carries. Capacities in transactions (packet and its ack) per second."""

    name: str
    """``legacy`` or ``inline`` (:data:`PROFILES`), or a name of your own for a measured radio."""
    label: str
    """For messages: ``legacy protocol``, ``Crazyradio 2.0 inline mode``."""
    capacity_single_pps: float
    """With one link on the dongle [packets/s]."""
    capacity_shared_pps: float
    """All links together with two or more on the dongle [packets/s] (switching costs)."""
    base_rtt_ms: float
    """A ping's round trip on an idle radio, one link [ms]: two transactions."""
    queue_per_link: float
    """Packets each link keeps queued or in flight when the radio is full (the wait's bound)."""
    source: str = ""
    """Where the figures come from."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"RadioProfile.name must be a non-empty string, got {self.name!r}")
        for key in ("capacity_single_pps", "capacity_shared_pps", "base_rtt_ms", "queue_per_link"):
            _positive(f"RadioProfile.{key}", getattr(self, key))

    def capacity_pps(self, links: int) -> float:
        """Total packets/s the dongle carries for ``links`` links (>= 1)."""
        if isinstance(links, bool) or not isinstance(links, int) or links < 1:
            raise ValueError(f"links must be an integer >= 1, got {links!r}")
        return self.capacity_single_pps if links == 1 else self.capacity_shared_pps

    def service_time_s(self, links: int) -> float:
        """One transaction's time on the dongle [s] with ``links`` links: 1 / capacity."""
        return 1.0 / self.capacity_pps(links)

    def max_wait_s(self, links: int) -> float:
        """The longest mean wait in the radio's queues [s]: every link's queue full."""
        return links * self.queue_per_link * self.service_time_s(links)

    def with_capacity(self, pps: float) -> RadioProfile:
        """This profile with a measured capacity [packets/s] (one link and shared alike), the round
        trip scaled with it (two transactions): ``[[radios]] capacity_pps``."""
        _positive("capacity_pps", pps)
        return replace(self, capacity_single_pps=float(pps), capacity_shared_pps=float(pps),
                       base_rtt_ms=self.base_rtt_ms * self.capacity_single_pps / float(pps),
                       source=f"{self.source}; capacity measured: {pps:g} packets/s")


LEGACY = RadioProfile(
    "legacy", "legacy protocol", capacity_single_pps=400.0, capacity_shared_pps=200.0,
    base_rtt_ms=2e3 / 400.0, queue_per_link=2.5,
    source="one link ~400 pk/s (bitcraze/crazyflie-lib-python#467); 2 CFs ~100 pk/s each, ~30 ms "
           "round trip (bitcraze/crazyradio2-firmware PR #25)")
INLINE = RadioProfile(
    "inline", "Crazyradio 2.0 inline mode", capacity_single_pps=1274.0, capacity_shared_pps=1370.0,
    base_rtt_ms=2e3 / 1274.0, queue_per_link=2.8,
    source="1 CF 1274 pk/s, 3 ms; 2 CFs 1370 pk/s, 5.7 ms; 3 CFs 1368 pk/s, 8 ms "
           "(bitcraze/crazyradio2-firmware#23, PR #25; firmware >= 5.1)")
PROFILES: dict[str, RadioProfile] = {p.name: p for p in (LEGACY, INLINE)}
"""The profiles a configuration names (``[radio] protocol``, ``[[radios]] protocol``)."""


@dataclass(frozen=True)
class LinkDemand:
    """The packets one link needs each second (a drone as the station flies it)."""

    setpoint_hz: float
    """RPYT setpoints (``station.control_rate_hz``) [1/s]."""
    extpose_hz: float
    """External poses (``station.extpose_rate_hz``; 0: none) [1/s]."""
    telemetry_hz: float
    """Log-block packets from the Crazyflie, all blocks together [1/s]."""
    ping_hz: float = PING_HZ
    """cflib's latency pings [1/s] (each: one packet up, its echo down)."""

    def __post_init__(self) -> None:
        for key in ("setpoint_hz", "extpose_hz", "telemetry_hz", "ping_hz"):
            _non_negative(f"LinkDemand.{key}", getattr(self, key))

    @classmethod
    def of(cls, setpoint_hz: float, extpose_hz: float, log_periods_ms: Iterable[float],
           ping_hz: float = PING_HZ) -> LinkDemand:
        """A link's demand from the station's rates [Hz] and its log blocks' periods [ms]."""
        periods = list(log_periods_ms)
        for p in periods:
            _positive("a log block's period [ms]", p)
        return cls(float(setpoint_hz), float(extpose_hz), sum(1e3 / p for p in periods), float(ping_hz))

    @property
    def uplink_pps(self) -> float:
        return self.setpoint_hz + self.extpose_hz + self.ping_hz

    @property
    def downlink_pps(self) -> float:
        return self.telemetry_hz + self.ping_hz

    @property
    def packets_per_s(self) -> float:
        """Radio transactions per second: the downlink rides on the uplink's acks (null packets
        when there is nothing to send), so the larger of the two."""
        return max(self.uplink_pps, self.downlink_pps)


@dataclass(frozen=True)
class LinkShare:
    """What one link gets from a shared radio."""

    demand_pps: float
    served_pps: float
    loss: float
    """Fraction of the link's packets the radio does not carry (0..1)."""
    setpoint_hz: float
    """Setpoints that reach the drone [1/s]."""
    extpose_hz: float
    telemetry_hz: float
    """Log-block packets that reach the station [1/s]."""
    rtt_ms: float
    """Mean round trip of a packet and its answer [ms] (what cflib's ping measures)."""


@dataclass(frozen=True)
class RadioLoad:
    """A shared radio's state for the demands of its links (:func:`radio_load`)."""

    profile: RadioProfile
    links: int
    demand_pps: float
    capacity_pps: float
    utilisation: float
    """Σ demand / capacity (may exceed 1)."""
    loss: float
    """Fraction of all demanded packets not carried (0 up to capacity)."""
    wait_ms: float
    """Mean wait in the radio's queues [ms]."""
    rtt_ms: float
    """Mean round trip [ms]: ``profile.base_rtt_ms + wait_ms``."""
    shares: tuple[LinkShare, ...] = field(default_factory=tuple)

    @property
    def over_capacity(self) -> bool:
        return self.utilisation > 1.0 + 1e-9

    @property
    def crowded(self) -> bool:
        """At or above :data:`WARN_UTILISATION` (not necessarily over)."""
        return self.utilisation >= WARN_UTILISATION

    def describe(self) -> str:
        """One line with the numbers, e.g. ``4 drones × 160 pk/s = 640 pk/s of its 1370 pk/s
        (Crazyradio 2.0 inline mode): 47 %, round trip ~3.7 ms``."""
        each = {round(s.demand_pps) for s in self.shares}
        n = self.links
        what = "drone" if n == 1 else "drones"
        if len(each) == 1:
            head = f"{n} {what} × {each.pop()} pk/s = {self.demand_pps:.0f} pk/s"
        else:
            head = f"{n} {what}, {' + '.join(f'{s.demand_pps:.0f}' for s in self.shares)} = " \
                   f"{self.demand_pps:.0f} pk/s"
        line = (f"{head} of its {self.capacity_pps:.0f} pk/s ({self.profile.label}): "
                f"{100 * self.utilisation:.0f} %")
        if self.over_capacity:
            slowest = min(self.shares, key=lambda s: s.served_pps)
            line += (f", {100 * self.loss:.0f} % of the packets lost: a drone gets setpoints at "
                     f"{slowest.setpoint_hz:.0f} Hz and {slowest.telemetry_hz:.0f} telemetry packets/s, "
                     f"round trip ~{self.rtt_ms:.0f} ms")
        else:
            line += f", round trip ~{self.rtt_ms:.1f} ms"
        return line


def _fair_shares(capacity: float, demands: Sequence[float]) -> list[float]:
    """Max-min fair split of ``capacity`` (water filling): a link that needs less than an equal
    turn gets all it needs, the rest is split among the others."""
    out = [0.0] * len(demands)
    left = float(capacity)
    todo = sorted(range(len(demands)), key=lambda i: demands[i])
    while todo:
        turn = left / len(todo)
        i = todo[0]
        if demands[i] <= turn:
            out[i] = demands[i]
            left -= demands[i]
            todo.pop(0)
        else:
            for j in todo:
                out[j] = turn
            break
    return out


def polls_continuously(demand: LinkDemand, capacity_pps: float, links: int) -> bool:
    """Whether cflib's driver thread of a link with ``demand`` keeps a request at the dongle all the
    time: it polls again at once after every acknowledgement and relaxes (waits up to 10 ms) only
    after more than :data:`CFLIB_EMPTY_ACKS_BEFORE_RELAX` empty ones in a row
    (``cflib/crtp/radiodriver.py``); each poll takes a turn of the ``links`` links, ``links / C``,
    so a link whose packets come more often than one per 10 turns never relaxes."""
    return demand.packets_per_s * CFLIB_EMPTY_ACKS_BEFORE_RELAX * links > capacity_pps


def radio_load(profile: RadioProfile, demands: Sequence[LinkDemand], *, polling: bool = True) -> RadioLoad:
    """The state of one radio that carries the links ``demands`` (the module's model).

    ``polling`` (cflib's driver, the default): a link that polls continuously
    (:func:`polls_continuously`: at this station's 160 packets/s, every one) keeps the dongle busy
    with null packets between its own, so every packet waits its turn behind the other links'
    polls: the queues are full whatever the demand, the wait is at its bound and the round trip is
    the saturated one the measurements give (a ping through cflib on a shared radio costs as much
    at 10 % of its capacity as at 90 %). What grows with the demand is then only the loss past the
    capacity. ``polling=False``: a client that sends only what it has (the M/D/1 wait)."""
    if not isinstance(profile, RadioProfile):
        raise ValueError(f"expected a RadioProfile, got {type(profile).__name__}")
    demands = list(demands)
    if not demands or not all(isinstance(d, LinkDemand) for d in demands):
        raise ValueError("radio_load needs at least one LinkDemand")
    n = len(demands)
    capacity = profile.capacity_pps(n)
    wanted = [d.packets_per_s for d in demands]
    total = sum(wanted)
    rho = total / capacity
    bound = profile.max_wait_s(n)
    # M/D/1 below capacity, bounded by the queues; at or over capacity, or with links that poll
    # all the time, the queues are full
    saturated = rho >= 1.0 or (polling and any(polls_continuously(d, capacity, n) for d in demands))
    wait = bound if saturated else min(rho / (2.0 * capacity * (1.0 - rho)), bound)
    rtt = profile.base_rtt_ms + 1e3 * wait
    served = _fair_shares(capacity, wanted) if total > capacity else wanted
    shares = []
    for d, want, got in zip(demands, wanted, served, strict=True):
        up = min(1.0, got / d.uplink_pps) if d.uplink_pps > 0 else 1.0
        down = min(1.0, got / d.downlink_pps) if d.downlink_pps > 0 else 1.0
        shares.append(LinkShare(want, got, 0.0 if want == 0 else max(0.0, 1.0 - got / want),
                                d.setpoint_hz * up, d.extpose_hz * up, d.telemetry_hz * down, rtt))
    loss = 0.0 if total <= capacity else 1.0 - capacity / total
    return RadioLoad(profile, n, total, capacity, rho, loss, 1e3 * wait, rtt, tuple(shares))

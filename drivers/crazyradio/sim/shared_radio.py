"""A simulated Crazyradio shared by several links: what a fleet on too few radios does in the lab.

The capacity figures are :mod:`groundstation.drivers.crazyradio.radio_capacity`'s (one
:class:`~groundstation.drivers.crazyradio.radio_capacity.RadioProfile` per dongle: a transaction, one
uplink packet and its acknowledgement, takes ``profile.service_time_s(links)``). This module plays
the packets of the simulated links through that capacity one transaction at a time, as cflib's
radio driver does (``cflib/crtp/radiodriver.py``, cflib 0.1.34), so latency and loss come out of the
traffic itself rather than from a formula:

* **One transaction at a time per dongle, the links in turn.** cflib runs one ``_SharedRadio``
  thread per dongle; each link's driver thread hands it one packet and waits for the ack before it
  builds the next (``_RadioDriverThread.run``), so the dongle's queue holds at most one request per
  link and serves them first come, first served: a round robin.
* **Polling.** A link sends its next uplink packet, or a null packet (0xFF) when it has none, right
  after each ack; after more than 10 empty acks in a row it waits up to 10 ms for a packet to send
  (``emptyCtr > 10`` -> ``waitTime = 0.01``). The downlink rides on the acks: each transaction brings
  back at most one packet of the Crazyflie's transmit queue.
* **Queues.** The station's link keeps one setpoint and one external pose waiting and a newer one
  replaces it (``drivers/crazyradio/link.py`` OneSlotMailbox): in the lab cflib's ``send_packet``
  blocks on its one-slot out queue meanwhile. Over UDP nothing blocks, so the simulated radio does
  that replacing itself: a queued setpoint or pose that a newer one of the same kind finds still
  waiting is superseded (counted; the newer takes its place in the line). Other packets (TOC,
  parameters, log control, pings) wait in order (cflib would block the sender: a delay, not a
  loss), up to :attr:`SharedRadioConfig.uplink_queue` per link. The Crazyflie's transmit queue holds
  ``CRTP_TX_QUEUE_SIZE`` = 120 packets and ``crtpSendPacket`` does not wait
  (crazyflie-firmware ``src/modules/src/crtp.c``): log packets beyond it are dropped.
* **Air loss and ARC.** With an ``air_loss`` probability per transmission, the nRF24 on the dongle
  retries ARC = 3 times (cflib sets ``set_arc(3)``); a transaction whose 4 tries all fail returns no
  ack, and cflib sends the same packet again at once (``if ackStatus.ack is False: ... continue``):
  the packet is delayed by one more transaction, not lost. 100 failures in a row (the station sets
  110) close the link; the simulator counts them (``ack_failures``) and leaves the closing to
  :class:`~groundstation.drivers.crazyradio.sim.server.LinkFaults`.

Deterministic: the model is driven by the times it is given (:meth:`SharedRadio.offer_up`,
:meth:`SharedRadio.run_until`) and its only randomness is a seeded generator, so a test drives it
without a clock. :class:`~groundstation.drivers.crazyradio.sim.server.SimServer` feeds it with the
monotonic clock.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.control.parameter_error import ParameterError
from groundstation.drivers.crazyradio.radio_capacity import PROFILES, RadioProfile

CFLIB_EMPTY_ACKS_BEFORE_RELAX = 10
"""cflib polls at once after each ack until more than this many in a row came back empty."""
CFLIB_RELAX_S = 0.01
"""Then it waits up to this long [s] for a packet to send before polling again."""
CFLIB_ARC = 3
"""Retries of the dongle's radio per transaction (cflib ``_nr_of_arc_retries``)."""
CRTP_TX_QUEUE_SIZE = 120
"""The Crazyflie's CRTP transmit queue [packets] (crazyflie-firmware src/modules/src/crtp.c)."""

_PORT_COMMANDER = 3
_PORT_LOCALIZATION = 6
_PORT_GENERIC_SETPOINT = 7
_LATENCY_BINS_MS = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, math.inf)


def latest_wins_key(datagram: bytes) -> tuple[int, int] | None:
    """The kind of a packet that a newer one of the same kind replaces while it waits (the
    station's one-slot mailboxes: RPYT setpoints on the commander port, generic setpoints, and
    localization packets, the first data byte telling the type apart); None for the others."""
    if not datagram:
        return None
    header = datagram[0]
    port = (header >> 4) & 0x0F
    if port in (_PORT_COMMANDER, _PORT_GENERIC_SETPOINT):
        return (header & 0xF3, -1)
    if port == _PORT_LOCALIZATION:
        return (header & 0xF3, datagram[1] if len(datagram) > 1 else -1)
    return None


def is_setpoint(datagram: bytes) -> bool:
    return bool(datagram) and ((datagram[0] >> 4) & 0x0F) in (_PORT_COMMANDER, _PORT_GENERIC_SETPOINT)


@dataclass(frozen=True)
class SharedRadioConfig:
    """How one simulated dongle behaves beyond its capacity figures."""

    uplink_queue: int = 64
    """Packets one link keeps waiting besides its setpoint and pose (TOC, parameters, pings)."""
    downlink_queue: int = CRTP_TX_QUEUE_SIZE
    air_loss: float = 0.0
    """Probability that one transmission (of 1 + ARC) is lost on air, in [0, 1)."""
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("uplink_queue", "downlink_queue"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ParameterError(f"shared radio {name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.air_loss, int | float) and 0.0 <= self.air_loss < 1.0):
            raise ParameterError(f"shared radio air_loss must be in [0, 1), got {self.air_loss!r}")


@dataclass
class LatencyStats:
    """Waits [s] summed, their maximum, and a histogram on ``bins_ms`` (upper bin edges [ms], the
    last infinite; default :data:`_LATENCY_BINS_MS`)."""

    count: int = 0
    total_s: float = 0.0
    max_s: float = 0.0
    hist: list[int] = field(default_factory=list)
    bins_ms: tuple[float, ...] = _LATENCY_BINS_MS

    def __post_init__(self) -> None:
        if not self.hist:
            self.hist = [0] * len(self.bins_ms)

    def add(self, wait_s: float) -> None:
        self.count += 1
        self.total_s += wait_s
        if wait_s > self.max_s:
            self.max_s = wait_s
        # the first bin whose upper edge is at least the wait
        self.hist[bisect_left(self.bins_ms, wait_s * 1e3)] += 1

    def percentile_ms(self, q: float) -> float:
        """The upper edge of the bin holding the ``q`` quantile [ms] (the maximum for the last)."""
        if not self.count:
            return 0.0
        need = q * self.count
        seen = 0
        for k, n in enumerate(self.hist):
            seen += n
            if seen >= need:
                edge = self.bins_ms[k]
                return round(min(edge, self.max_s * 1e3), 3)
        return round(self.max_s * 1e3, 3)

    def summary(self) -> dict:
        return {"mean_ms": round(1e3 * self.total_s / self.count, 3) if self.count else 0.0,
                "p99_ms_at_most": self.percentile_ms(0.99), "max_ms": round(self.max_s * 1e3, 3)}


@dataclass
class LinkRadioCounters:
    """One link's packets through the shared radio."""

    up_offered: int = 0
    up_carried: int = 0
    up_superseded: int = 0
    """Setpoints and poses a newer one replaced while they waited."""
    up_dropped: int = 0
    """Other packets beyond :attr:`SharedRadioConfig.uplink_queue`."""
    setpoints_carried: int = 0
    down_offered: int = 0
    down_carried: int = 0
    down_dropped: int = 0
    """Packets the Crazyflie's full transmit queue refused."""
    transactions: int = 0
    carrying: int = 0
    """Transactions that carried a packet up or down (the others: a null poll and an empty ack)."""
    null_polls: int = 0
    ack_failures: int = 0
    up_wait: LatencyStats = field(default_factory=LatencyStats)
    down_wait: LatencyStats = field(default_factory=LatencyStats)


@dataclass
class _Link:
    up: deque = field(default_factory=deque)
    """(offered at [s], datagram, latest-wins key or None), in order."""
    down: deque = field(default_factory=deque)
    """(queued at [s], datagram)."""
    queued: bool = False
    """A request of this link waits at the dongle (at most one: cflib's thread waits for its ack)."""
    request: tuple | None = None
    """The packet the request carries: (offered at, datagram) or None for a null packet."""
    want_at: float = 0.0
    """When the link's thread hands the dongle its next request (when not ``queued``)."""
    relaxed: bool = False
    """More than 10 empty acks in a row: it waits for a packet to send, polling every 10 ms."""
    empty_acks: int = 0
    open: bool = True
    counters: LinkRadioCounters = field(default_factory=LinkRadioCounters)


class SharedRadio:
    """One simulated dongle serving ``links`` links (module docstring).

    ``deliver_up(link, datagram, t)`` receives the uplink packets the radio carried (to the
    Crazyflie), ``deliver_down(link, datagram, t)`` the downlink packets (to the station), both at the
    time ``t`` [s] their transaction ended, in time order, from inside :meth:`run_until`."""

    def __init__(self, profile: RadioProfile | str, links: int,
                 deliver_up: Callable[[int, bytes, float], None],
                 deliver_down: Callable[[int, bytes, float], None],
                 config: SharedRadioConfig | None = None, start_s: float = 0.0) -> None:
        if isinstance(profile, str):
            if profile not in PROFILES:
                raise ParameterError(f"radio protocol must be one of {sorted(PROFILES)}, got {profile!r}")
            profile = PROFILES[profile]
        if isinstance(links, bool) or not isinstance(links, int) or links < 1:
            raise ParameterError(f"a shared radio needs at least one link, got {links!r}")
        self.profile = profile
        self.config = config or SharedRadioConfig()
        self.deliver_up = deliver_up
        self.deliver_down = deliver_down
        self.links = [_Link(want_at=start_s) for _ in range(links)]
        self._rng = np.random.default_rng(self.config.seed)
        self._fifo: deque[int] = deque()
        self._free_at = start_s
        """When the dongle finishes its current transaction [s]."""
        self._tau = profile.service_time_s(links)
        self.start_s = start_s
        self.busy_s = 0.0
        self.now_s = start_s
        self._running = False
        self._idle: list[int] = list(range(links))
        """The open links with no request at the dongle (the ones whose next request is pending)."""

    # ------------------------------------------------------------------ inputs

    def offer_up(self, link: int, datagram: bytes, t: float) -> None:
        """A packet from the station for ``link`` at time ``t`` [s] (from inside a delivery: at
        that transaction's time)."""
        t = self._catch_up(t)
        lk = self.links[link]
        c = lk.counters
        c.up_offered += 1
        key = latest_wins_key(datagram)
        if key is not None:
            for k, (_, _, other) in enumerate(lk.up):
                if other == key:
                    del lk.up[k]          # superseded: the newer one goes to the back of the line
                    c.up_superseded += 1
                    break
        elif sum(1 for e in lk.up if e[2] is None) >= self.config.uplink_queue:
            c.up_dropped += 1
            return
        lk.up.append((t, datagram, key))
        if lk.relaxed and not lk.queued and lk.want_at > t:
            lk.want_at = t            # the waiting thread takes it at once

    def offer_down(self, link: int, datagram: bytes, t: float) -> None:
        """A packet the Crazyflie of ``link`` sends at time ``t`` [s] (into its transmit queue; from
        inside a delivery, such as a reply to the packet delivered: at that transaction's time)."""
        t = self._catch_up(t)
        lk = self.links[link]
        lk.counters.down_offered += 1
        if len(lk.down) >= self.config.downlink_queue:
            lk.counters.down_dropped += 1
            return
        lk.down.append((t, datagram))

    def set_open(self, link: int, is_open: bool) -> None:
        """A closed link (its client gone) neither polls nor takes turns; its queues are emptied."""
        lk = self.links[link]
        if lk.open == is_open:
            return
        lk.open = is_open
        if not is_open:
            lk.up.clear()
            lk.down.clear()
            lk.relaxed = False
            lk.empty_acks = 0
            if link in self._idle:
                self._idle.remove(link)
        elif not lk.queued:
            lk.want_at = self.now_s
            self._idle.append(link)

    # ------------------------------------------------------------------ the dongle

    def next_event_s(self) -> float:
        """When something next happens without new input [s] (inf: idle)."""
        t = math.inf
        if self._fifo:
            t = self._free_at + self._tau
        for i in self._idle:
            t = min(t, self.links[i].want_at)
        return t

    def _catch_up(self, t: float) -> float:
        if self._running or t <= self.now_s:
            return self.now_s       # (an event due at now_s itself waits for the next run_until)
        self.run_until(t)
        return t

    def run_until(self, t: float) -> None:
        """Play every request and transaction up to time ``t`` [s]."""
        if t < self.now_s or self._running:
            return
        self._running = True
        try:
            self._run_until(t)
        finally:
            self._running = False

    def _run_until(self, t: float) -> None:
        links, idle, fifo, tau = self.links, self._idle, self._fifo, self._tau
        inf = math.inf
        while True:
            # the earliest request of a link that has none at the dongle (open ones only)
            t_want, who = inf, -1
            for i in idle:
                w = links[i].want_at
                if w < t_want:
                    t_want, who = w, i
            # (the head of a non-empty line started at _free_at: _enqueue sets it when the line was empty)
            t_done = self._free_at + tau if fifo else inf
            if t_want <= t and t_want < t_done:
                idle.remove(who)
                self._enqueue(who, t_want if t_want > self.now_s else self.now_s)
                continue
            if t_done <= t:
                i = self._transact(t_done)
                lk = links[i]
                if lk.open:
                    if lk.want_at <= t_done:
                        self._enqueue(i, t_done)    # polls again at once (what the loop would do next)
                    else:
                        idle.append(i)
                continue
            break
        self.now_s = t

    def _enqueue(self, i: int, t: float) -> None:
        lk = self.links[i]
        lk.queued = True
        if lk.up:
            offered, datagram, _ = lk.up.popleft()
            lk.request = (offered, datagram)
        else:
            lk.request = None
        if not self._fifo:
            self._free_at = max(self._free_at, t)
        self._fifo.append(i)
        self.now_s = max(self.now_s, t)

    def _transact(self, t_done: float) -> int:
        """The head of the line's transaction, ending at ``t_done``; returns its link."""
        i = self._fifo.popleft()
        lk = self.links[i]
        c = lk.counters
        self.busy_s += self._tau
        self._free_at = t_done
        self.now_s = t_done
        c.transactions += 1
        acked = True
        if self.config.air_loss > 0.0:
            tries = self._rng.random(CFLIB_ARC + 1) < self.config.air_loss
            acked = not bool(np.all(tries))
        lk.queued = False
        lk.want_at = t_done
        if not acked:
            c.ack_failures += 1
            # cflib sends the same packet again at once: it goes back to the head of the link's line
            if lk.request is not None:
                lk.up.appendleft((*lk.request, latest_wins_key(lk.request[1])))
            lk.request = None
            return i
        if lk.request is None:
            c.null_polls += 1
        else:
            offered, datagram = lk.request
            c.up_carried += 1
            c.up_wait.add(t_done - offered)
            if is_setpoint(datagram):
                c.setpoints_carried += 1
            self.deliver_up(i, datagram, t_done)
        carried = lk.request is not None
        lk.request = None
        if lk.down:
            carried = True
            queued_at, datagram = lk.down.popleft()
            c.down_carried += 1
            c.down_wait.add(t_done - queued_at)
            lk.empty_acks = 0
            lk.relaxed = False
            self.deliver_down(i, datagram, t_done)
        else:
            lk.empty_acks += 1
            if lk.empty_acks > CFLIB_EMPTY_ACKS_BEFORE_RELAX:
                lk.empty_acks = CFLIB_EMPTY_ACKS_BEFORE_RELAX
                lk.relaxed = True
        if carried:
            c.carrying += 1
        if lk.relaxed and not lk.up:
            lk.want_at = t_done + CFLIB_RELAX_S
        if not lk.open:
            lk.want_at = math.inf
        return i

    # ------------------------------------------------------------------ outputs

    def restart_counters(self, t: float) -> None:
        """Count from time ``t`` [s] afresh (a flight's figures without its connect's TOC traffic)."""
        self.run_until(t)
        for lk in self.links:
            lk.counters = LinkRadioCounters()
        self.start_s = max(t, self.now_s)
        self.busy_s = 0.0

    def counters(self, link: int) -> LinkRadioCounters:
        return self.links[link].counters

    def report(self, names: Sequence[str] | None = None) -> dict:
        """The radio's load, loss and latency and each link's share, as JSON-ready numbers, since it
        started or :meth:`restart_counters`: ``busy`` the share of the time the dongle was in a
        transaction (cflib's polling keeps it near 1 whenever telemetry flows), ``load`` the share
        spent on transactions that carried a packet, ``uplink_loss`` the station's packets
        superseded or dropped, ``downlink_loss`` the Crazyflies' packets their full transmit queue
        refused, ``uplink_wait`` from a packet's arrival to its ack; per drone the setpoints per
        second that reached its firmware."""
        elapsed = max(self.now_s - self.start_s, 1e-9)
        cs = [lk.counters for lk in self.links]
        names = list(names) if names is not None else [str(i) for i in range(len(cs))]
        up_off = sum(c.up_offered for c in cs)
        lost = sum(c.up_superseded + c.up_dropped for c in cs)
        down_off = sum(c.down_offered for c in cs)
        wait = LatencyStats()
        for c in cs:
            wait.count += c.up_wait.count
            wait.total_s += c.up_wait.total_s
            wait.max_s = max(wait.max_s, c.up_wait.max_s)
            wait.hist = [a + b for a, b in zip(wait.hist, c.up_wait.hist, strict=True)]
        return {
            "protocol": self.profile.name, "links": len(cs),
            "capacity_pps": round(1.0 / self._tau, 1),
            "seconds": round(elapsed, 2),
            "busy": round(min(self.busy_s / elapsed, 1.0), 4),
            "load": round(sum(c.carrying for c in cs) * self._tau / elapsed, 4),
            "transactions_per_s": round(sum(c.transactions for c in cs) / elapsed, 1),
            "null_poll_share": round(sum(c.null_polls for c in cs)
                                     / max(1, sum(c.transactions for c in cs)), 4),
            "uplink_offered_per_s": round(up_off / elapsed, 1),
            "uplink_loss": round(lost / up_off, 4) if up_off else 0.0,
            "downlink_offered_per_s": round(down_off / elapsed, 1),
            "downlink_loss": round(sum(c.down_dropped for c in cs) / down_off, 4) if down_off else 0.0,
            "uplink_wait": wait.summary(),
            "ack_failures": sum(c.ack_failures for c in cs),
            "drones": {
                name: {
                    "setpoint_hz": round(c.setpoints_carried / elapsed, 1),
                    "uplink_carried_per_s": round(c.up_carried / elapsed, 1),
                    "uplink_superseded": c.up_superseded, "uplink_dropped": c.up_dropped,
                    "downlink_carried_per_s": round(c.down_carried / elapsed, 1),
                    "downlink_dropped": c.down_dropped,
                    "downlink_queued": len(lk.down),
                    "uplink_wait": c.up_wait.summary(), "downlink_wait": c.down_wait.summary(),
                }
                for name, c, lk in zip(names, cs, self.links, strict=True)
            },
        }

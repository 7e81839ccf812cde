"""Each Crazyradio's packet budget from the configuration, and what its links measured.

The configuration puts drones on radios (``radio://N/...``: the same N for several drones shares
one Crazyradio; a simulated drone's ``[[drones]] radio``); each drone's link needs about
``max(uplink, downlink)`` packets per second (drivers/crazyradio/radio_capacity.py: setpoints at
``station.control_rate_hz``, poses at ``station.extpose_rate_hz``, the log blocks, cflib's pings),
and each radio carries what its profile says (``[radio] protocol``, ``[[radios]]``). Parsing a
configuration refuses one over a radio's capacity (``station_config._check_radios``, whatever the
configuration came from); here the station

* warns about a crowded radio (:data:`WARN_UTILISATION` and over: the queue's wait has grown and a
  reconnect's TOC traffic fills it) and about capacity figures cflib cannot reach (a
  ``protocol = "inline"`` radio flown through cflib 0.1.34, which speaks the legacy protocol):
  :func:`budget_warnings`, logged when a real-time session starts and printed by ``check``;
* reports each radio (:func:`radio_budgets`, :meth:`RadioBudget.to_dict`): its drones, demand,
  capacity, utilisation, the model's loss and round trip, and the setpoint rate each drone gets;
* joins what the links measured per radio (:func:`measured_radio`): the worst packet loss and ping
  latency of its drones (the links' own counters: the IMU block's timestamps and cflib's pings, over
  radio and over UDP alike, so the simulated shared radio shows in them) and, over radio, cflib's
  transaction rates (``uplink_rate`` and ``downlink_rate`` of its radio link statistics).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

from groundstation.config.station_config import Config, RadioGroup, link_demand, radio_groups
from groundstation.drivers.crazyradio.radio_capacity import WARN_UTILISATION, RadioLoad, radio_load

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RadioBudget:
    """One Crazyradio as configured, and the model's figures for it."""

    label: str
    """``radio 0`` or ``cf1's own radio``."""
    key: int | str | None
    drones: tuple[str, ...]
    uris: tuple[str, ...]
    load: RadioLoad

    @property
    def status(self) -> str:
        """``ok``, ``crowded`` (>= :data:`WARN_UTILISATION`) or ``over`` (beyond its capacity)."""
        return "over" if self.load.over_capacity else "crowded" if self.load.crowded else "ok"

    def line(self) -> str:
        return f"{self.label}: {self.load.describe()}"

    def to_dict(self) -> dict:
        load = self.load
        return {
            "radio": self.label, "drones": list(self.drones), "protocol": load.profile.name,
            "demand_pps": round(load.demand_pps, 1), "capacity_pps": round(load.capacity_pps, 1),
            "utilisation": round(load.utilisation, 3), "status": self.status,
            "model_loss": round(load.loss, 3), "model_rtt_ms": round(load.rtt_ms, 2),
            "setpoint_hz": {name: round(share.setpoint_hz, 1)
                            for name, share in zip(self.drones, load.shares, strict=True)},
        }


def _budget(cfg: Config, group: RadioGroup) -> RadioBudget:
    demand = link_demand(cfg)
    load = radio_load(group.profile, [demand] * len(group.drones))
    return RadioBudget(group.label, group.key, tuple(cfg.drones[i].name for i in group.drones),
                       tuple(cfg.drones[i].uri for i in group.drones), load)


def radio_budgets(cfg: Config) -> list[RadioBudget]:
    """Every radio of ``cfg`` (station_config ``radio_groups``) with its load."""
    return [_budget(cfg, g) for g in radio_groups(cfg)]


def budget_warnings(cfg: Config) -> list[str]:
    """One line per radio that is crowded, and per radio whose figures cflib cannot reach."""
    out = []
    for b in radio_budgets(cfg):
        if b.status != "ok":
            out.append(f"{b.line()}: at or above {100 * WARN_UTILISATION:.0f} % the radio's queue grows "
                       "and a reconnect's traffic fills it; give some of its drones another Crazyradio")
        real = [u for u in b.uris if u.startswith("radio://")]
        if real and b.load.profile.name == "inline":
            out.append(f"{b.label}: counted with Crazyradio 2.0 inline-mode figures, but the station's "
                       "links go through cflib 0.1.34, which speaks the legacy protocol (about 400 pk/s "
                       "for one link, 200 for several): measure the radio and give its [[radios]] table "
                       "capacity_pps")
    return out


def log_budget_warnings(cfg: Config) -> list[str]:
    """:func:`budget_warnings`, each logged as a warning (a real-time session's start)."""
    lines = budget_warnings(cfg)
    for line in lines:
        _log.warning("radio budget: %s", line)
    return lines


@dataclass(frozen=True)
class MeasuredRadio:
    """What one radio's links measured over a window."""

    loss: float | None
    """The worst packet loss of its drones (the IMU block's own counters), 0..1."""
    latency_ms: float | None
    """The worst ping latency (95th percentile) of its drones that answered one [ms]."""
    packets_per_s: float | None
    """cflib's transactions per second over the radio (its links' uplink rates summed); None over
    UDP (cflib's UDP driver reports no radio statistics)."""


def measured_radio(healths: Sequence, uplink_rates: Sequence[float | None] = ()) -> MeasuredRadio:
    """Join a radio's links' ``LinkHealth`` (and cflib's uplink transaction rates, where reported)."""
    losses = [float(h.packet_loss) for h in healths]
    latencies = [float(h.latency_ms) for h in healths if getattr(h, "pings_answered", 0)]
    rates = [float(r) for r in uplink_rates if r is not None]
    return MeasuredRadio(max(losses) if losses else None, max(latencies) if latencies else None,
                         sum(rates) if rates else None)

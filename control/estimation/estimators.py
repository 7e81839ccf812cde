"""Choosing a drone's estimator from configuration: the ESEKF (Algorithm 1) or the KF (Algorithm 2).

The service (later) reads ``EstimatorConfig`` per drone from its TOML file; covariances live in
the noise dataclasses of each filter (:class:`~groundstation.control.estimation.esekf.EsekfNoise`,
:class:`~groundstation.control.estimation.position_kf.PositionKfNoise`), whose defaults document where each
number comes
from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from groundstation.control.estimation.esekf import Esekf, EsekfNoise
from groundstation.control.estimation.position_kf import PositionKf, PositionKfNoise
from groundstation.control.vehicle.params import CrazyflieParams

ESTIMATOR_KINDS = ("esekf", "kf")


@dataclass(frozen=True)
class EstimatorConfig:
    kind: str = "esekf"
    """``"esekf"``: IMU-driven error-state EKF; ``"kf"``: the thesis's position/bias KF."""
    esekf_noise: EsekfNoise = field(default_factory=EsekfNoise)
    kf_noise: PositionKfNoise = field(default_factory=PositionKfNoise)

    def __post_init__(self) -> None:
        if self.kind not in ESTIMATOR_KINDS:
            raise ValueError(f"estimator kind must be one of {ESTIMATOR_KINDS}, got {self.kind!r}")


def make_estimator(config: EstimatorConfig, params: CrazyflieParams) -> Esekf | PositionKf:
    """A fresh filter of the configured kind (the KF needs the vehicle's mass)."""
    if config.kind == "esekf":
        return Esekf(config.esekf_noise)
    return PositionKf(params.total_mass, config.kf_noise)

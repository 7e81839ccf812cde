"""The estimation bench's scenario, short: the ESEKF beats the plain alternatives and is safe."""

import pytest

from groundstation.bench.bench_estimation import run, summarise
from groundstation.control.estimation.esekf import Esekf
from groundstation.control.estimation.estimators import EstimatorConfig, make_estimator
from groundstation.control.estimation.position_kf import PositionKf
from groundstation.control.vehicle.params import CRAZYFLIE_2_0

pytestmark = pytest.mark.slow


def test_thesis_helix_esekf_beats_finite_differences_and_the_complementary_filter():
    s = summarise(run(3, duration=10.0, settle_s=4.0))
    assert s["pos_rmse_m"] < 0.001
    assert s["vel_rmse_mps"] < s["fd_vel_rmse_mps"] / 10.0
    assert s["tilt_rmse_deg"] < s["complementary_tilt_rmse_deg"] / 10.0
    assert s["kf_vel_rmse_mps"] < s["fd_vel_rmse_mps"] / 5.0
    assert s["nees_consistent"]


def test_outliers_are_rejected_and_a_sign_flipped_quaternion_is_harmless():
    res = run(5, duration=8.0, outliers=((6.0, "jump"), (6.5, "flip"), (7.0, "sign")), settle_s=5.0)
    assert res["outliers"] == [("jump", False), ("flip", False), ("sign", True)]
    assert summarise(res)["pos_rmse_m"] < 0.001


def test_estimator_is_chosen_by_configuration():
    assert isinstance(make_estimator(EstimatorConfig("esekf"), CRAZYFLIE_2_0), Esekf)
    assert isinstance(make_estimator(EstimatorConfig("kf"), CRAZYFLIE_2_0), PositionKf)
    with pytest.raises(ValueError, match="estimator kind"):
        EstimatorConfig("ukf")

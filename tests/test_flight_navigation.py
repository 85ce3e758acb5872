"""The tracking budget (what margin a path needs for how well PX4 knows where it is), the
sim's estimator model against the figures measured on the real PX4, and reading PX4's
accuracy over MAVLink from ``octopilot sim``."""

from __future__ import annotations

import numpy as np
import pytest

from octopilot.flight._estimator import NAV_MODELS, EstimatorModel
from octopilot.flight.mission import check_margin, goal_tolerance_for
from octopilot.flight.navigation import NavAccuracy, tracking_budget

VISION = NavAccuracy(0.008, 0.006, "vision")
GPS = NavAccuracy(0.29, 0.30, "gps", gps_h_acc=0.9, gps_v_acc=1.78)


def test_budget_follows_accuracy_and_speed():
    v1, v2 = tracking_budget(VISION, 1.0), tracking_budget(VISION, 2.0)
    g1 = tracking_budget(GPS, 1.0)
    # vision: the measured floor (0.10 m estimate error, 0.21 m controller at 1 m/s)
    assert v1.navigation == pytest.approx(0.10) and v1.total == pytest.approx(0.31)
    assert v2.total > v1.total
    # GPS: 3.5 sigma of EKF2's figure and a controller chasing the estimate's jumps
    assert g1.navigation == pytest.approx(3.5 * 0.30)
    assert 1.5 < g1.total < 2.0
    assert "gps" in g1.describe() and "0.300 m 1-sigma" in g1.describe()
    # a worse estimate always needs more margin
    assert tracking_budget(NavAccuracy(0.5, 0.5, "gps"), 1.0).total > g1.total
    # and the goal tolerance follows it: 0.15-0.2 m with vision, 0.9 m with GPS
    assert goal_tolerance_for(VISION) == pytest.approx(0.17)
    assert goal_tolerance_for(GPS) == pytest.approx(0.9)


def test_margin_check_names_the_passage_and_the_ways_out():
    from octopilot.flight import MarginError

    b = tracking_budget(GPS, 1.0)
    with pytest.raises(MarginError) as err:
        check_margin(0.16, np.array([0.5, 3.05, 1.3]), b, None, radius=0.4)
    msg = str(err.value)
    assert msg.startswith("refusing to take off: the narrowest passage of the path, at "
                          "(0.50, 3.05, 1.30), leaves 0.160 m beyond the 0.4 m radius")
    assert f"expected tracking error {b.total:.3f} m" in msg
    assert "no speed is slow enough" in msg and "--vision" in msg
    # with vision a slower speed is the way out where it is enough
    bv = tracking_budget(VISION, 2.0)
    with pytest.raises(MarginError, match=r"a slower --speed \(1 m/s or less\)"):
        check_margin(0.31, np.zeros(3), bv, None, radius=0.25)
    # a given margin below the budget is refused before anything else
    with pytest.raises(MarginError, match="--margin 0.1 m is below the expected tracking"):
        check_margin(1.0, np.zeros(3), bv, 0.1, radius=0.25)
    # enough: nothing raised
    check_margin(0.4, np.zeros(3), bv, None, radius=0.25)
    check_margin(0.4, np.zeros(3), bv, 0.35, radius=0.25)


def _error_stats(model, seconds=1200.0, dt=0.05, seed=3):
    est = EstimatorModel(NAV_MODELS[model], seed)
    errs = []
    for _ in range(int(seconds / dt)):
        est.step(dt)
        errs.append(est.error)
    return np.array(errs)


def test_gps_estimator_matches_what_px4_sih_showed():
    e = _error_stats("gps")
    h = np.hypot(e[:, 0], e[:, 1])
    v = np.abs(e[:, 2])
    # measured on PX4 SIH: horizontal 0.41 m median, 0.67 m 95th percentile; vertical
    # 0.31 / 0.86 m (one 78 s flight: the model is looser, over 20 minutes)
    assert 0.25 < np.median(h) < 0.55 and 0.5 < np.percentile(h, 95) < 1.0
    assert 0.15 < np.median(v) < 0.5 and 0.5 < np.percentile(v, 95) < 1.1
    # slow: correlated over seconds (autocorrelation 0.74-0.86 at 2 s on PX4)
    x = e[:, 0] - e[:, 0].mean()
    lag = int(2.0 / 0.05)
    assert np.mean(x[:-lag] * x[lag:]) / x.var() > 0.6


def test_vision_estimator_is_centimetres():
    e = np.linalg.norm(_error_stats("vision", 300.0), axis=1)
    assert np.median(e) < 0.05 and np.percentile(e, 95) < 0.08
    assert np.abs(_error_stats("exact", 10.0)).max() == 0.0

"""The simulated vehicle's position estimate: PX4's EKF2 error, modelled (internal to the sim).

``octopilot sim`` flies its vehicle on an *estimate* of its position, as PX4 does, and reports
that estimate in LOCAL_POSITION_NED; the truth goes out as HIL_STATE_QUATERNION, as PX4 SIH's
does. The estimate is the truth plus an error whose statistics were measured on the real PX4
in ``../shared/px4-sitl`` (SIH quadrotor; estimate from LOCAL_POSITION_NED against SIH's
ground truth, sampled at 50 Hz):

- ``gps`` (PX4's default: simulated GPS, 0.2 m horizontal / 0.5 m vertical white noise at
  the receiver): the estimate wanders. Over a 78 s flight per-axis error standard deviations
  0.15-0.20 m (horizontal) and 0.36 m (vertical) around offsets of 0.15-0.31 m that held
  for the whole flight; autocorrelation 0.74-0.86 after 2 s, 0.39-0.66 after 4 s, about 0.2
  after 8 s; the horizontal error 0.41 m median, 0.67 m 95th percentile, 0.81 m largest, the
  vertical 0.31 / 0.86 / 0.97 m; sample-to-sample (50 Hz) steps of 0.5-1 cm. Modelled per
  axis as two first-order Gauss-Markov processes, a slow one (60 s, the offsets) and a fast
  one (8 s: autocorrelation 0.88 after 1 s, 0.61 after 4 s), low-passed over 1 s (EKF2's
  estimate is smooth at short scales), plus 0.5 cm of white noise.
  EKF2 reported 0.28-0.31 m (1-sigma) the whole time; GPS_RAW_INT eph 0.7 m, epv 1.1 m,
  h_acc 0.9 m, v_acc 1.78 m: what the sim reports.
- ``vision`` (external vision fused, EKF2_EV_CTRL 15): the estimate follows the fused poses;
  measured 0.025-0.03 m median, 0.06 m 95th percentile, 0.074 m largest from the truth
  (EKF2 reporting 0.006-0.017 m). Modelled as a 0.5 s Gauss-Markov process of 0.02 m per
  axis on top of the last pose received, moved on by its velocity. Without poses for
  :data:`VISION_LOSS` seconds there is no position any more.
- ``exact``: the estimate is the truth (octopilot's tests of the controller alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["NavModel", "NAV_MODELS", "EstimatorModel", "VISION_LOSS"]

#: seconds without a vision pose after which the estimate is gone (EKF2 stops using a source
#: after EKF2_NOAID_TOUT = 5 s of dead reckoning; PX4 declares the local position invalid
#: well before that once its accuracy degrades; 1 s here)
VISION_LOSS = 1.0


@dataclass(frozen=True)
class NavModel:
    """Error figures of one position source (per axis, metres and seconds)."""

    name: str
    slow_sigma: tuple[float, float]  # (horizontal, vertical) of the slow process
    slow_tau: float
    fast_sigma: tuple[float, float]
    fast_tau: float
    white: float
    reported: tuple[float, float]  # EKF2's pos_horiz_accuracy, pos_vert_accuracy
    gps: tuple[int, int, int, int] | None  # eph cm, epv cm, h_acc mm, v_acc mm
    smooth: float = 1.0  # s, the low-pass on the two processes


NAV_MODELS = {
    "gps": NavModel("gps", (0.20, 0.28), 60.0, (0.22, 0.30), 8.0, 0.005, (0.29, 0.30),
                    (70, 110, 900, 1780)),
    "vision": NavModel("vision", (0.0, 0.0), 60.0, (0.02, 0.02), 0.5, 0.0, (0.008, 0.006),
                       None, smooth=0.05),
    "exact": NavModel("exact", (0.0, 0.0), 60.0, (0.0, 0.0), 1.0, 0.0, (0.001, 0.001), None),
}


class EstimatorModel:
    """The error of the simulated estimate, stepped with the physics.

    ``error`` (NED metres) is added to the truth (``gps``, ``exact``) or to the last fused
    vision pose (``vision``) to give the estimate.
    """

    def __init__(self, model: NavModel, seed: int | None = None) -> None:
        self.model = model
        self.rng = np.random.default_rng(seed)
        sig = np.array([model.slow_sigma[0], model.slow_sigma[0], model.slow_sigma[1]])
        # start the slow process in its stationary distribution: PX4's offset at boot
        self._slow = self.rng.normal(0.0, 1.0, 3) * sig
        self._fast = np.zeros(3)
        self._smooth = self._slow.copy()  # what EKF2's filtering makes of the two
        self._slow_sig = sig
        self._fast_sig = np.array([model.fast_sigma[0], model.fast_sigma[0],
                                   model.fast_sigma[1]])

    def step(self, dt: float) -> None:
        m = self.model
        for state, sig, tau in ((self._slow, self._slow_sig, m.slow_tau),
                                (self._fast, self._fast_sig, m.fast_tau)):
            a = math.exp(-dt / tau)
            state *= a
            state += sig * math.sqrt(max(1.0 - a * a, 0.0)) * self.rng.normal(0.0, 1.0, 3)
        # a Gauss-Markov path is rough at short scales, EKF2's estimate is not: low-pass it
        # (1 s), which leaves the seconds-long statistics as they are
        k = min(dt / m.smooth, 1.0)
        self._smooth += (self._slow + self._fast - self._smooth) * k

    @property
    def error(self) -> np.ndarray:
        w = self.model.white
        noise = self.rng.normal(0.0, w, 3) if w > 0 else 0.0
        return self._smooth + noise

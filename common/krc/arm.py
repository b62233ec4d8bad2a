"""The arm's response to the commanded pose: transport delay, first-order lag, noise.

Real RSI loops show tens of ms between a correction and the arm following it
(KRC_INTERFACE.md). The model, per IPO cycle k of length ``cycle_s``:

    target_k  = RSol_{k-d}                                   (d = transport delay, cycles)
    ist_{k+1} = ist_k + alpha * wrap(target_k - ist_k),      alpha = 1 - exp(-cycle_s / tau)
    RIst_k    = ist_k + n_k,   n_k ~ N(0, diag(noise_mm^2 x3, noise_deg^2 x3))

Poses are KUKA ``[X, Y, Z, A, B, C]`` in mm and deg; angle differences are wrapped, so the
lag never takes the long way round +-180 deg. ``tau = 0`` follows the delayed RSol exactly.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from common.pose import add_correction, mm_rad_to_mm_deg, pose_difference_mm_rad


def lag_gain(cycle_s: float, tau_s: float) -> float:
    """Per-cycle gain of a first-order lag sampled every ``cycle_s``: ``1 - exp(-dt/tau)``."""
    return 1.0 if tau_s <= 0 else 1.0 - math.exp(-cycle_s / tau_s)


class ArmResponse:
    """The actual pose RIst following the commanded pose RSol (see the module docstring)."""

    def __init__(self, start_pose_mm_deg: np.ndarray, *, cycle_s: float, delay_cycles: int,
                 tau_s: float, noise_mm: float, noise_deg: float, seed: int) -> None:
        start = np.asarray(start_pose_mm_deg, dtype=float)
        self._ist = start.copy()
        self._history: deque[np.ndarray] = deque([start.copy()] * (delay_cycles + 1),
                                                 maxlen=delay_cycles + 1)
        self._alpha = lag_gain(cycle_s, tau_s)
        self._noise_sd = np.array([noise_mm] * 3 + [noise_deg] * 3, dtype=float)
        self._rng = np.random.default_rng(seed)

    @property
    def ist_mm_deg(self) -> np.ndarray:
        """The noise-free actual pose (mm, deg), shape (6,)."""
        return self._ist.copy()

    def step(self, rsol_mm_deg: np.ndarray) -> None:
        """Advance one cycle with the commanded pose ``rsol_mm_deg`` of this cycle."""
        self._history.append(np.asarray(rsol_mm_deg, dtype=float).copy())
        target = self._history[0]
        error_mm_deg = mm_rad_to_mm_deg(pose_difference_mm_rad(target, self._ist))
        self._ist = add_correction(self._ist, self._alpha * error_mm_deg)

    def measure(self) -> np.ndarray:
        """RIst as the controller reports it: the actual pose plus repeatability noise."""
        return add_correction(self._ist, self._rng.normal(0.0, 1.0, 6) * self._noise_sd)

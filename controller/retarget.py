"""Blendshape frames → servo angles: the retargeting stage of the data flow.

`Retargeter` is a pure map (weights, then the linkage curve, then the calibrated limits); the
stateful speed and acceleration limits that follow it are the next stage, `controller/safety.py`.
Whatever arrives — NaN, inf, values far outside [0, 1], channels missing — is neutralised and
clipped before it is mapped.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from animaface.controller.profile import HeadProfile
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES, canonical_name

log = logging.getLogger(__name__)


def sanitize_frame(values: np.ndarray) -> np.ndarray:
    """Blendshape weights made safe to map: NaN/inf → 0 (neutral), everything clipped to [0, 1]."""
    v = np.asarray(values, dtype=np.float64)
    v = np.where(np.isfinite(v), v, 0.0)
    return np.clip(v, 0.0, 1.0, out=v)


def frame_from_mapping(weights: Mapping[str, float]) -> np.ndarray:
    """A 52-channel ARKit frame from {name: weight}; missing channels are neutral, unknown ones ignored."""
    frame = np.zeros(len(ARKIT_NAMES))
    for name, value in weights.items():
        canon = canonical_name(name)
        if canon is None:
            log.warning("ignoring unknown blendshape %r", name)
            continue
        frame[ARKIT_INDEX[canon]] = value
    return frame


class Retargeter:
    """The profile's mapping as arrays: angles = limits(neutral + curve(W @ frame)).

    Each curve is stored as its start point plus per-segment widths and slopes (padded with
    empty segments to a common count), so all servos are mapped in a few array operations:
    curve(a) = y0 + Σ_j slope_j · clip(a − x_j, 0, width_j), with a held inside the curve's ends.
    """

    def __init__(self, profile: HeadProfile) -> None:
        self.names = profile.servo_names
        n = len(self.names)
        self.weights = np.zeros((n, len(ARKIT_NAMES)))
        curves = [s.mapping.curve if s.mapping else [(0.0, 0.0), (1.0, 0.0)] for s in profile.servos]
        k = max(len(c) for c in curves) - 1
        self._x = np.zeros((n, k))
        self._width = np.zeros((n, k))
        self._slope = np.zeros((n, k))
        self._x0 = np.zeros(n)
        self._x1 = np.zeros(n)
        self._y0 = np.zeros(n)
        for i, (servo, curve) in enumerate(zip(profile.servos, curves)):
            if servo.mapping is not None:
                for name, w in servo.mapping.weights.items():
                    self.weights[i, ARKIT_INDEX[name]] = w
            xs, ys = (np.array(v, dtype=float) for v in zip(*curve))
            seg = len(xs) - 1
            self._x[i, :seg] = xs[:-1]
            self._width[i, :seg] = np.diff(xs)
            self._slope[i, :seg] = np.diff(ys) / np.diff(xs)
            self._x0[i], self._x1[i], self._y0[i] = xs[0], xs[-1], ys[0]
        self.neutral = np.array([s.neutral_deg for s in profile.servos])
        self.lower = np.array([s.min_deg for s in profile.servos])
        self.upper = np.array([s.max_deg for s in profile.servos])

    def _curve(self, act: np.ndarray) -> np.ndarray:
        a = np.clip(act, self._x0, self._x1)[..., None]
        along = np.clip(a - self._x, 0.0, self._width)
        return self._y0 + (along * self._slope).sum(axis=-1)

    def angles(self, frames: np.ndarray) -> np.ndarray:
        """(T, 52) ARKit frames → (T, S) servo angles in degrees, inside the calibrated limits."""
        act = sanitize_frame(np.atleast_2d(frames)) @ self.weights.T
        return np.clip(self.neutral + self._curve(act), self.lower, self.upper)

    def angles_at(self, frames_per_servo: np.ndarray) -> np.ndarray:
        """(T, S, 52): servo i mapped from its own frame → (T, S) angles. Used when servos lead by different times."""
        act = np.einsum("tsc,sc->ts", sanitize_frame(frames_per_servo), self.weights)
        return np.clip(self.neutral + self._curve(act), self.lower, self.upper)

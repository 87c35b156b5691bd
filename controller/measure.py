"""Measurements shared by the sim summary, tests and (later) evaluation: lag and tracking error."""

from __future__ import annotations

import numpy as np


def xcorr_lag_s(reference: np.ndarray, measured: np.ndarray, rate_hz: float, max_lag_s: float = 0.25,
                resolution_s: float = 0.001) -> float:
    """How late `measured` follows `reference` (seconds; positive = late), by cross-correlation.

    Both are sampled at `rate_hz` on the same clock. They are interpolated to `resolution_s` so the
    answer is finer than one sample, mean-removed, and the lag with the highest normalised
    correlation within ±max_lag_s wins. A flat signal has no lag to find: NaN.
    """
    ref = np.asarray(reference, dtype=np.float64)
    mea = np.asarray(measured, dtype=np.float64)
    if ref.shape != mea.shape or ref.ndim != 1:
        raise ValueError("reference and measured must be 1-D and the same length")
    if ref.size < 4 or np.ptp(ref) < 1e-9 or np.ptp(mea) < 1e-9:
        return float("nan")
    t = np.arange(ref.size) / rate_hz
    fine = np.arange(0.0, t[-1], resolution_s)
    r = np.interp(fine, t, ref)
    m = np.interp(fine, t, mea)
    r -= r.mean()
    m -= m.mean()
    max_k = min(int(round(max_lag_s / resolution_s)), fine.size - 2)
    best_k, best = 0, -np.inf
    for k in range(-max_k, max_k + 1):
        a, b = (r[: r.size - k], m[k:]) if k >= 0 else (r[-k:], m[: m.size + k])
        denom = np.sqrt(np.dot(a, a) * np.dot(b, b))
        score = np.dot(a, b) / denom if denom > 0 else -np.inf
        if score > best:
            best, best_k = score, k
    return best_k * resolution_s


def rms(a: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """Root mean square."""
    return np.sqrt(np.mean(np.square(a), axis=axis))

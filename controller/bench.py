"""Benchmarks of the controller's own work, returned as plain dicts for `animaface bench` to print."""

from __future__ import annotations

import time

import numpy as np

from animaface.calibration.profile import load_profile, shipped_profiles
from animaface.controller.retarget import Retargeter, SafetyLimiter


def retarget_cost(seconds: float = 1.0) -> dict[str, dict[str, float]]:
    """Per shipped profile: microseconds to map one 52-channel frame and pass it through the limiter.

    This is the per-cycle cost of the live path (one frame at a time), not the batched offline
    path, because a 100 Hz loop pays it every cycle.
    """
    rng = np.random.default_rng(0)
    frames = rng.random((256, 52))
    out: dict[str, dict[str, float]] = {}
    for name in sorted(shipped_profiles()):
        profile = load_profile(name)
        rt = Retargeter(profile)
        lim = SafetyLimiter(profile, profile.control_period_s)
        n = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            lim.step(rt.angles(frames[n % 256])[0])
            n += 1
        elapsed = time.perf_counter() - t0
        out[name] = {"servos": len(profile.servos), "us_per_frame": elapsed / n * 1e6, "frames": n}
    return out

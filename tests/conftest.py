"""Shared fixtures: the shipped profiles and small tracks written by the project's own writers."""

from __future__ import annotations

import numpy as np
import pytest

from animaface.calibration.profile import HeadProfile, load_profile
from animaface.controller.sample import synthesize_track
from animaface.controller.track import Track


@pytest.fixture(scope="session")
def sim_profile() -> HeadProfile:
    return load_profile("sim")


@pytest.fixture()
def small_track() -> Track:
    """Two seconds of the demo's babble: real jaw, lip and corner motion."""
    full = synthesize_track()
    keep = full.times <= 2.0
    return Track(full.times[keep], full.names, full.values[keep])


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)

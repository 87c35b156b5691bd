"""Shared fixtures: the shipped profiles and small tracks written by the project's own writers."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import numpy as np
import pytest

from animaface.calibration import ranges
from animaface.sim.workbench import VirtualHead
from animaface.calibration.busio import open_head
from animaface.calibration.poses import set_poses
from animaface.controller.profile import HeadProfile, load_profile, parse_profile
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.sample import synthesize_track
from animaface.controller.track import Track


@pytest.fixture(scope="module", autouse=True)
def _collect_between_modules() -> None:
    """The worker's garbage collected once a module, while no emulator runs (see _no_long_gc_pauses)."""
    gc.unfreeze()
    gc.collect()
    gc.freeze()


@pytest.fixture(autouse=True)
def _no_long_gc_pauses() -> None:
    """What earlier tests left is out of the collector's sight during this one. A worker that has run
    many tests holds ~480 000 objects, and a full collection of them took up to 0.37 s on a quiet
    machine (over a second under load): an in-process emulator then answers nothing in time and its
    servos look unplugged. Objects from before are never scanned again; the module's collection above
    frees their garbage cycles."""
    gc.freeze()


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


def generous(profile: HeadProfile) -> HeadProfile:
    """The profile with waits a loaded test machine never outlasts."""
    data = profile.model_dump(mode="json", exclude_none=True)
    data["bus"].update(timeout_ms=300.0, latency_timer_ms=150.0)
    return parse_profile(data, profile.name)


# --- a head on the virtual workbench, calibrated (what `calibrate range` and `pose` would leave) ---

REST = {"jaw": 700.0, "lip_upper": 3300.0, "lip_lower": 1500.0, "corner_left": 2500.0, "corner_right": 1900.0,
        "cheek_left": 400.0, "cheek_right": 3600.0}


def calibrate_on_bench(vh: VirtualHead, profile: HeadProfile) -> HeadProfile:
    """Range calibration from the bench's true stops (what a hand sweep records), written to the servos."""
    solutions = {}
    for s in profile.servos:
        lk = vh.linkages[s.name]
        m = lookup_model(s.model)
        t = ranges.Track(m.resolution)
        for deg in (0.0, lk.lo_deg, lk.hi_deg, 0.0):
            t.update(round(lk.raw_at(deg)) % m.resolution)
        solutions[s.name] = ranges.solve(s.name, t, t.current, m, s.direction)
    bus = open_head(profile, vh.port)
    try:
        ranges.release_for_recording(bus, bus.servo_names)
        for name, sol in solutions.items():
            ranges.write_solution(bus, name, sol)
    finally:
        bus.close()
    new, _ = ranges.apply_to_profile(profile, solutions)
    new, _ = set_poses(new, {"neutral": {}, "jawOpen": {"jaw": 20.0, "lip_lower": 6.0},
                             "mouthSmileLeft": {"corner_left": 15.0}})
    return new


def calibrated_bench(template_name: str) -> Iterator[tuple[VirtualHead, HeadProfile]]:
    """The template's servos on the bench, calibrated, with waits long enough for a busy machine
    (an in-process emulator answers late then; the waits cost nothing while it answers)."""
    template = generous(load_profile(template_name))
    with VirtualHead(template, factory=False, rest_raw=REST, wrap_servo=None, link_rate_hz=300.0) as vh:
        vh.plug_all()
        yield vh, calibrate_on_bench(vh, template)

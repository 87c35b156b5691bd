"""Latency calibration recovers the dead time, time constant and top speed the sim's servos are given."""

from __future__ import annotations

import numpy as np
import pytest

from animaface.sim.workbench import VirtualHead
from animaface.calibration.busio import BusOptions, open_head
from animaface.calibration.latency import (
    LatencyError,
    StepRecord,
    apply_latency,
    calibrate_latency,
    fit_step,
    step_targets,
    top_speed,
)
from animaface.controller.profile import HeadProfile, load_profile, parse_profile
from animaface.sim.servo import ServoDynamics


def _response(td: float, tau: float, speed: float, amplitude: float, rng: np.random.Generator,
              n: int = 600, window: float = 0.4) -> StepRecord:
    """What the sim's servo model does after a step, sampled at jittered times, quantised to ticks."""
    dyn = ServoDynamics(td, tau, speed, 0.0002)
    dyn.command(0.0, amplitude)
    grid = np.arange(0.0, window, 0.0002)
    pos = np.array([dyn.step(t) for t in grid])
    t = np.sort(rng.uniform(0.0, window, n))
    deg = np.interp(t, grid, pos)
    deg = np.round(deg / 0.088) * 0.088
    return StepRecord("servo", 0.0, amplitude, t, deg)


def test_fit_recovers_a_known_response(rng: np.random.Generator) -> None:
    f = fit_step(_response(0.015, 0.04, 1000.0, 45 * 0.088, rng))  # goals are whole ticks
    assert f.dead_time_s == pytest.approx(0.015 - 0.0002, abs=0.0008)  # the model moves within its first step
    assert f.time_constant_s == pytest.approx(0.04, rel=0.03)
    assert f.settled and f.rms < 0.05


def test_top_speed_only_when_the_limit_was_reached(rng: np.random.Generator) -> None:
    saturated = _response(0.01, 0.04, 200.0, 30.0, rng, window=0.6)
    v, note = top_speed(saturated, 0.04)
    assert v == pytest.approx(200.0, rel=0.05) and note == ""
    free = _response(0.01, 0.04, 2000.0, 10.0, rng)
    v, note = top_speed(free, 0.04)
    assert v is None and "not reached" in note


def test_no_motion_is_an_error() -> None:
    flat = StepRecord("jaw", 0.0, 4.0, np.linspace(0, 0.3, 100), np.zeros(100))
    with pytest.raises(LatencyError, match="jaw: did not move"):
        fit_step(flat)


def test_step_targets_stay_inside_the_range() -> None:
    assert step_targets(0.0, -3.0, 30.0, 4.0, 4) == [4.0, 0.0, -3.0, 0.0]
    assert step_targets(0.0, 0.0, 30.0, 4.0, 3) == [4.0, 0.0, 4.0]


TRUTH = {"jaw": (0.020, 0.040, 250.0), "lip_upper": (0.015, 0.025, 400.0)}  # dead time s, time constant s, °/s


def _truth(profile: HeadProfile) -> HeadProfile:
    data = profile.model_dump(mode="json", exclude_none=True)
    for s in data["servos"]:
        if s["name"] in TRUTH:
            td, tau, v = TRUTH[s["name"]]
            s["latency"] = {"dead_time_s": td, "time_constant_s": tau}
            s["max_speed_dps"] = v
    return parse_profile(data, "truth")


@pytest.mark.realtime
@pytest.mark.parametrize("head,names", [("dynamixel_xl330", ["jaw", "lip_upper"]), ("feetech_sts3215", ["jaw"])])
def test_latency_calibration_through_the_real_sdk_measures_the_emulated_servos(head: str, names: list[str]) -> None:
    """The bench's servos move the MuJoCo face through a SimBus with the truth profile's dead time,
    time constant and speed; calibration through the real SDK measures them back.

    The chain runs in real time (driver, emulator thread, physics), so what it measures includes
    how promptly a busy machine serves the emulator: the test asks for the right figures within a
    factor the busiest run stays inside; how close they come is `animaface bench calibration`'s
    to say (docs/benchmarks.md: within 10 % on a quiet machine). The fit's own accuracy is exact
    above (`test_fit_recovers_a_known_response`)."""
    profile = load_profile(head)
    centre = {s.name: 2048.0 for s in profile.servos}  # linkages at the middle: the shipped offsets fit
    with VirtualHead(profile, factory=False, truth=_truth(profile), rest_raw=centre, wrap_servo=None) as vh:
        vh.plug_all()
        bus = open_head(profile, vh.port, options=BusOptions(timeout_ms=300.0, latency_timer_ms=150.0))  # loaded waits
        try:
            results = calibrate_latency(bus, names, steps=4, window_s=0.3, speed=head == "feetech_sts3215")
        finally:
            bus.safe_shutdown()
            bus.close()
    for name in names:
        td, tau, v = TRUTH[name]
        r = results[name]
        assert 0.5 * td <= r.dead_time_s <= 2.5 * td, r.describe()
        assert 0.5 * tau <= r.time_constant_s <= 2.5 * tau, r.describe()
        if head == "feetech_sts3215":
            assert r.max_speed_dps is not None and 0.5 * v <= r.max_speed_dps <= 2.0 * v, r.describe()
    new = apply_latency(profile, results)
    assert new.servo("jaw").latency.dead_time_s == round(results["jaw"].dead_time_s, 4)
    assert new.servo("lip_lower").latency == profile.servo("lip_lower").latency  # not measured, unchanged

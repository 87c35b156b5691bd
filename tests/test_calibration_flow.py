"""docs/calibration.md, start to finish: the example heads from the box to a profile that drives the sim face.

The same `animaface calibrate` commands the document gives, run against the virtual bench (the
real SDKs on the emulator, linkages and the MuJoCo face behind it), then the profile played on
the sim face as `animaface sim --head` does.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from animaface.sim.workbench import VirtualHead
from animaface.calibration.cli import calibrate_group
from animaface.controller.profile import load_profile
from animaface.calibration.store import read_profile
from animaface.controller.track import Track

pytestmark = pytest.mark.emulated  # in-process emulators answer against the wall clock: `make test` runs these apart

POSES = ["neutral: jaw=0", "jawOpen: jaw=24, lip_lower=8", "mouthClose: lip_lower=-6, lip_upper=-4",
         "mouthSmileLeft: corner_left=18, cheek_left=8", "mouthSmileRight: corner_right=18, cheek_right=8",
         "mouthPucker: corner_left=-12, corner_right=-12, lip_upper=6", "cheekPuff: cheek_left=25, cheek_right=25"]


def _run(runner: CliRunner, *args: object) -> str:
    out = runner.invoke(calibrate_group(), [str(a) for a in args], catch_exceptions=False, terminal_width=200)
    assert out.exit_code == 0, f"calibrate {' '.join(map(str, args))}:\n{out.output}"
    return out.output


@pytest.mark.parametrize("template", ["dynamixel_xl330", "feetech_sts3215"])
def test_the_documented_calibration_from_the_box_to_the_sim_face(template: str, tmp_path: Path,
                                                                  small_track: Track) -> None:
    from animaface.sim.session import run_sim

    head = tmp_path / "my_head.yaml"
    runner = CliRunner()
    with VirtualHead(load_profile(template), link_rate_hz=500.0) as bench:
        # 1. set-up: one servo at a time, straight from the box (ID 1, factory baud)
        for i, name in enumerate(load_profile(template).servo_names):
            bench.plug_only(name)
            out = _run(runner, "setup", "--head", head, "--port", bench.port, *(("--template", template) if i == 0 else ()),
                       "--servo", name, "--ids", "0-9", "--yes")
            assert f"{name}: " in out and "found at ID 1" in out
        # 2. range: every servo connected, hands move the limp joints while it records
        bench.plug_all()
        bench.sweep_in_background(duration_s=0.8)  # once the recorder reads the positions
        out = _run(runner, "range", "--head", head, "--seconds", 2.5, "--yes")
        assert "lip_upper" in out
        # 3. poses, then the mapping derived from them
        _run(runner, "pose", "--head", head, *[a for p in POSES for a in ("--set", p)], "--derive")
        full = template == "dynamixel_xl330"  # the Feetech head's latency and motion have their own tests
        if full:
            # 4. latency (of one servo here; a real run measures all)
            out = _run(runner, "latency", "--head", head, "--servo", "jaw", "--steps", 2, "--window", 0.3)
            assert "dead time" in out
        # 5. verify: registers, then a (quick) test motion through every pose
        out = _run(runner, "verify", "--head", head, "--motion-speed", 600, *(() if full else ("--no-motion",)))
        assert "every servo matches" in out and (not full or "moved through: neutral, jawOpen" in out), out
    profile = read_profile(head)
    assert profile.name == "my_head"
    truth = load_profile(template)
    for s in profile.servos:
        assert s.id == truth.servo(s.name).id
        assert s.eeprom_homing_offset is not None
        assert s.min_deg == pytest.approx(truth.servo(s.name).min_deg + 1.0, abs=0.5)
        assert s.max_deg == pytest.approx(truth.servo(s.name).max_deg - 1.0, abs=0.5)
    assert profile.servo("jaw").mapping.weights == {"jawOpen": 1.0}
    if full:
        measured, true = profile.servo("jaw").latency.dead_time_s, truth.servo("jaw").latency.dead_time_s
        assert 0.5 * true <= measured <= 2.5 * true  # a real-time measurement: its accuracy is benchmarked
    # 6. the new profile drives the sim face (what `animaface sim --head my_head.yaml --track …` plays)
    summary = run_sim(small_track, profile, None)
    assert summary.aperture_mm[1] > 10.0
    assert abs(summary.jaw_lag_ms) <= 20.0

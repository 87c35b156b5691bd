"""Poses: names, saving (from flags, from the servos' present positions), and the mapping derived from them."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from animaface.sim.workbench import VirtualHead
from animaface.calibration.cli import calibrate_group
from animaface.calibration.poses import (
    PoseError,
    Poser,
    derive_mapping,
    parse_assignments,
    parse_pose_name,
    pose_checklist,
    set_poses,
)
from animaface.controller.profile import HeadProfile, load_profile
from conftest import generous
from animaface.calibration.store import read_profile, save_profile
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES
from animaface.controller.retarget import Retargeter


def _frame(**values: float) -> np.ndarray:
    f = np.zeros(len(ARKIT_NAMES))
    for k, v in values.items():
        f[ARKIT_INDEX[k]] = v
    return f


def _angles(profile: HeadProfile, **values: float) -> dict[str, float]:
    return dict(zip(profile.servo_names, Retargeter(profile).angles(_frame(**values))[0]))


def test_pose_names() -> None:
    assert parse_pose_name("Neutral").text == "neutral"
    assert parse_pose_name("JawOpen") == parse_pose_name("jawOpen")
    half = parse_pose_name("jawOpen@0.5")
    assert (half.blendshape, half.value, half.text) == ("jawOpen", 0.5, "jawOpen@0.5")
    assert parse_pose_name("big_grin").blendshape is None
    with pytest.raises(PoseError, match=r"in \(0, 1\]"):
        parse_pose_name("jawOpen@1.5")
    assert parse_assignments("jawOpen: jaw=28, lip_lower=-6.5") == ("jawOpen", {"jaw": 28.0, "lip_lower": -6.5})
    with pytest.raises(PoseError, match="SERVO=DEG"):
        parse_assignments("jawOpen: jaw 28")


def test_checklist_is_neutral_then_every_mapped_blendshape() -> None:
    head = load_profile("dynamixel_xl330")
    checklist = pose_checklist(head)
    assert checklist[0] == "neutral"
    assert {"jawOpen", "mouthClose", "mouthPucker", "mouthSmileLeft", "mouthSmileRight", "cheekPuff"} <= set(checklist)
    assert checklist[1:] == sorted(checklist[1:], key=lambda b: ARKIT_INDEX[b])


def test_mapping_derived_from_poses_reproduces_every_pose() -> None:
    """Pose the face as the example head's own mapping would for each blendshape at 1; the derived
    mapping sends the servos back to exactly those poses."""
    head = load_profile("dynamixel_xl330")
    shapes = pose_checklist(head)[1:]
    poses = {"neutral": {s.name: s.neutral_deg for s in head.servos}}
    poses |= {b: _angles(head, **{b: 1.0}) for b in shapes}
    derived, notes = set_poses(head, poses)
    assert notes == []
    for b in shapes:
        got = _angles(derived, **{b: 1.0})
        for name, deg in poses[b].items():
            assert got[name] == pytest.approx(deg, abs=0.01), (b, name)
    # both sides of the upper lip raised at once add up, as in the example's own mapping (0.5 + 0.5 → 18°)
    both = _angles(derived, mouthUpperUpLeft=1.0, mouthUpperUpRight=1.0)
    assert both["lip_upper"] == pytest.approx(_angles(head, mouthUpperUpLeft=1.0, mouthUpperUpRight=1.0)["lip_upper"],
                                              abs=0.01)
    assert derived.servo("jaw").mapping.weights == {"jawOpen": 1.0}


def test_partial_poses_bend_the_curve_and_still_servos_get_no_mapping() -> None:
    head = load_profile("dynamixel_xl330")
    jaw = head.servo("jaw")
    poses = {"jawOpen": {"jaw": 28.0, "lip_lower": 0.2}, "jawOpen@0.5": {"jaw": 10.0}, "mouthClose": {"jaw": 0.0}}
    weights, curve = derive_mapping(jaw, 0.0, poses)  # type: ignore[misc]
    assert weights == {"jawOpen": 1.0}
    assert curve == [(0.0, 0.0), (0.5, 10.0), (1.0, 28.0)]
    assert derive_mapping(head.servo("lip_lower"), 0.0, poses) is None  # 0.2° is not a move
    new, notes = set_poses(head, poses)
    assert new.servo("lip_lower").mapping is None and any("lip_lower" in n for n in notes)


def test_additive_poses_extend_the_curve_to_the_range() -> None:
    head = load_profile("dynamixel_xl330")
    poses = {"mouthSmileLeft": {"cheek_left": 20.0}, "mouthSmileRight": {"cheek_left": 0.0},
             "cheekPuff": {"cheek_left": 20.0}, "mouthFrownLeft": {"cheek_left": -2.0}}
    weights, curve = derive_mapping(head.servo("cheek_left"), 0.0, poses)  # type: ignore[misc]
    assert weights == {"mouthSmileLeft": 1.0, "cheekPuff": 1.0, "mouthFrownLeft": -1.0}
    assert curve[-1] == (2.0, 35.0)  # 20 + 20 would be 40°: held at the range's end (max_deg 35)
    assert curve[0] == (-1.0, -2.0)


def test_neutral_pose_sets_neutral_and_poses_outside_the_range_are_refused() -> None:
    head = load_profile("dynamixel_xl330")
    new, _ = set_poses(head, {"neutral": {"jaw": 2.0}}, derive=False)
    assert new.servo("jaw").neutral_deg == 2.0 and new.poses == {"neutral": {"jaw": 2.0}}
    with pytest.raises(PoseError, match="outside its calibrated"):
        set_poses(head, {"jawOpen": {"jaw": 80.0}})


def test_poser_nudges_inside_the_range() -> None:
    poser = Poser.at_neutral(load_profile("dynamixel_xl330"))
    assert poser.name == "jaw"
    for _ in range(20):
        poser.nudge(1, coarse=True)
    assert poser.goals["jaw"] == 30.0  # max_deg
    poser.nudge(-1)
    assert poser.goals["jaw"] == 29.5
    poser.select(-1)
    assert poser.name == "cheek_right"


def test_pose_cli_from_flags_and_from_the_servos(tmp_path: Path) -> None:
    """--set saves angles; --capture saves where the (limp) servos are, e.g. after posing by hand."""
    head = tmp_path / "head.yaml"
    profile = generous(load_profile("feetech_sts3215"))  # waits a loaded machine keeps
    centre = {s.name: 2048.0 for s in profile.servos}
    with VirtualHead(profile, factory=False, rest_raw=centre, wrap_servo=None, link_rate_hz=300.0) as vh:
        vh.plug_all()
        save_profile(profile.model_copy(update={"bus": profile.bus.model_copy(update={"port": vh.port})}), head)
        runner = CliRunner()
        done = runner.invoke(calibrate_group(), ["pose", "--head", str(head), "--set", "neutral: jaw=0",
                                             "--set", "jawOpen: jaw=25, lip_lower=9"], catch_exceptions=False)
        assert done.exit_code == 0, done.output
        vh.move("corner_left", 18.0)
        vh.move("cheek_left", 7.0)
        time.sleep(0.05)
        done = runner.invoke(calibrate_group(), ["pose", "--head", str(head), "--capture", "mouthSmileLeft"],
                             catch_exceptions=False)
        assert done.exit_code == 0, done.output
        assert "poses still to record: mouthClose" in done.output
        p = read_profile(head)
        assert p.poses["jawOpen"] == {**{s.name: 0.0 for s in profile.servos}, "jaw": 25.0, "lip_lower": 9.0}
        assert p.poses["mouthSmileLeft"]["corner_left"] == pytest.approx(18.0, abs=0.1)
        assert p.servo("jaw").mapping == profile.servo("jaw").mapping  # not derived while poses are missing
        done = runner.invoke(calibrate_group(), ["pose", "--head", str(head), "--derive"], catch_exceptions=False)
        assert done.exit_code == 0, done.output
    p = read_profile(head)
    assert p.servo("jaw").mapping.weights == {"jawOpen": 1.0}
    assert p.servo("corner_left").mapping.weights == {"mouthSmileLeft": 1.0}
    assert p.servo("cheek_left").mapping.curve[-1][1] == pytest.approx(7.0, abs=0.1)

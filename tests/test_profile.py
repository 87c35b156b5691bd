"""Head profiles: the shipped ones load, and every kind of mistake gets file, field and fix."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from animaface.controller.profile import dump_profile, load_profile, parse_profile, shipped_profiles
from animaface.controller.errors import ProfileError

SHIPPED = ("sim", "dynamixel_xl330", "feetech_sts3215")


def test_shipped_profiles_exist() -> None:
    assert set(SHIPPED) <= set(shipped_profiles())


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_profile_loads_and_maps_jaw_lips_cheeks(name: str) -> None:
    profile = load_profile(name)
    mapped = {ch for s in profile.servos if s.mapping for ch in s.mapping.weights}
    assert "jawOpen" in mapped
    assert {"mouthClose", "mouthPucker", "mouthSmileLeft", "mouthSmileRight"} <= mapped
    assert "cheekPuff" in mapped
    assert parse_profile(yaml.safe_load(dump_profile(profile)), "round-trip") == profile


def _raw() -> dict:
    return yaml.safe_load(Path(shipped_profiles()["sim"]).read_text())


def _write(tmp_path: Path, raw: dict) -> Path:
    p = tmp_path / "head.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


@pytest.mark.parametrize(
    "mutate,expect",
    [
        (lambda r: r["servos"][0].update(min_deg=30), r"servos\[0\] \(jaw\): min_deg \(30.0\) must be below max_deg"),
        (lambda r: r["servos"][0].update(neutral_deg=40), r"servos\[0\] \(jaw\): neutral_deg \(40.0\) must lie within"),
        (lambda r: r["servos"][1].update(max_speed_dps=-1), r"servos\[1\] \(lip_upper\).max_speed_dps: Input should be greater than 0"),
        (lambda r: r["servos"][0].pop("latency"), r"servos\[0\] \(jaw\).latency: required field is missing"),
        (lambda r: r["servos"][0].update(colour="red"), r"servos\[0\] \(jaw\).colour: unknown field"),
        (lambda r: r["servos"][0]["mapping"]["weights"].update(jawOpn=1.0), r"mapping.weights: .*'jawOpn' is not an ARKit blendshape name \(did you mean 'jawOpen'\?\)"),
        (lambda r: r["servos"][0]["mapping"].update(curve=[[0, 0], [0, 5]]), r"curve activations .* must strictly increase"),
        (lambda r: r["servos"][0]["mapping"].update(curve=[[0, 0], [1, 40]]), r"mapping curve reaches 40° .* outside min_deg..max_deg \(-2..25\)"),
        (lambda r: r["servos"][1].update(name="jaw"), r"servo names must be unique; repeated: jaw"),
        (lambda r: r["servos"][1].update(id=1), r"servo ids must be unique on one bus; repeated: \[1\]"),
        (lambda r: r["servos"][0].update(model="XL330-M288"), r"servo 'jaw' has model 'XL330-M288', which a sim bus does not drive"),
        (lambda r: r.update(schema_version=7), r"schema_version: this animaface reads schema_version 1, not 7"),
        (lambda r: r["bus"].update(kind="can"), r"bus.kind: Input should be 'sim', 'dynamixel' or 'feetech'"),
        (lambda r: r["servos"][0].update(direction=2), r"direction"),
        (lambda r: r["servos"][1].update(sim_joint="jaw"), r"two servos play the same sim joint \(jaw\)"),
        (lambda r: r["servos"][0].update(min_deg=float("-inf")), r"servos\[0\] \(jaw\).min_deg: Input should be a finite number"),
        (lambda r: r["servos"][0].update(max_deg=float("inf")), r"servos\[0\] \(jaw\).max_deg: Input should be a finite number"),
        (lambda r: r["servos"][0].update(max_deg=1e9), r"servos\[0\] \(jaw\).max_deg: Input should be less than or equal to 360"),
        (lambda r: r["bus"].update(timeout_ms=float("nan")), r"bus.timeout_ms: Input should be a finite number"),
    ],
)
def test_profile_errors_name_file_field_fix(tmp_path: Path, mutate, expect: str) -> None:
    raw = _raw()
    mutate(raw)
    path = _write(tmp_path, raw)
    with pytest.raises(ProfileError, match=expect) as info:
        load_profile(path)
    assert str(info.value).startswith(str(path))


def test_yaml_syntax_error_names_line(tmp_path: Path) -> None:
    p = tmp_path / "head.yaml"
    p.write_text("name: x\nservos: [\n  - {\n")
    with pytest.raises(ProfileError, match=r"head.yaml: line \d+, column \d+: not valid YAML"):
        load_profile(p)


def test_not_a_mapping_and_not_found(tmp_path: Path) -> None:
    p = tmp_path / "head.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ProfileError, match="a head profile is a YAML mapping"):
        load_profile(p)
    with pytest.raises(ProfileError, match="neither a head profile file nor a shipped profile; use a .yaml path or one of: .*sim"):
        load_profile("no_such_head")
    with pytest.raises(ProfileError, match="head profile not found"):
        load_profile(tmp_path / "missing.yaml")

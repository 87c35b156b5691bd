"""Profile files: atomic writes that survive a crash, a backup of the previous version, validation on load."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from animaface.calibration import store
from animaface.controller.profile import SCHEMA_VERSION, HeadProfile, load_profile, parse_profile
from animaface.controller.errors import ProfileError


def _renamed(profile: HeadProfile, name: str) -> HeadProfile:
    data = profile.model_dump(mode="json", exclude_none=True)
    data["name"] = name
    return parse_profile(data, name)


@pytest.fixture()
def head(tmp_path: Path) -> Path:
    path = tmp_path / "head.yaml"
    store.save_profile(load_profile("dynamixel_xl330"), path)
    return path


def test_save_then_load_is_the_same_profile_with_a_header(head: Path) -> None:
    assert store.read_profile(head) == load_profile("dynamixel_xl330")
    assert head.read_text().startswith("# head profile written by animaface calibrate")
    assert f"schema_version: {SCHEMA_VERSION}" in head.read_text()
    assert not store.backup_path(head).exists()  # nothing to back up the first time


def test_the_previous_version_is_kept_as_a_backup(head: Path) -> None:
    first = head.read_bytes()
    store.save_profile(_renamed(load_profile("dynamixel_xl330"), "second"), head)
    assert store.backup_path(head).read_bytes() == first
    assert store.read_profile(head).name == "second"
    store.save_profile(_renamed(load_profile("dynamixel_xl330"), "third"), head)
    assert load_profile(store.backup_path(head)).name == "second"  # only the one before


def test_a_failed_write_leaves_the_old_file_and_no_temp(head: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = head.read_bytes()

    def boom(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        store.save_profile(_renamed(load_profile("dynamixel_xl330"), "never"), head, backup=False)
    assert head.read_bytes() == before
    assert store.stale_temps(head) == []


@pytest.mark.parametrize("crash_in", ["write", "fsync", "replace"])
def test_a_crash_mid_write_leaves_the_old_file_intact(head: Path, crash_in: str) -> None:
    """The process dies (os._exit: no cleanup, no flush of Python buffers) at three moments of the write."""
    before = head.read_bytes()
    script = textwrap.dedent(f"""
        import os
        from animaface.calibration import store
        from animaface.controller.profile import load_profile, parse_profile
        data = load_profile("dynamixel_xl330").model_dump(mode="json", exclude_none=True)
        data["name"] = "crashed"
        profile = parse_profile(data, "x")
        if {crash_in!r} == "write":
            real_fdopen = os.fdopen
            class Half:  # writes half of what it is given, then the process dies
                def __init__(self, f): self.f = f
                def __enter__(self): return self
                def __exit__(self, *a): self.f.close()
                def write(self, b): self.f.write(b[: len(b) // 2]); self.f.flush(); os._exit(3)
                def __getattr__(self, n): return getattr(self.f, n)
            os.fdopen = lambda fd, mode: Half(real_fdopen(fd, mode))
        elif {crash_in!r} == "fsync":
            os.fsync = lambda fd: os._exit(3)
        else:
            os.replace = lambda a, b: os._exit(3)
        store.save_profile(profile, {str(head)!r}, backup=False)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 3, done.stderr
    assert head.read_bytes() == before
    assert store.read_profile(head).name == "dynamixel_xl330"
    assert len(store.stale_temps(head)) == 1  # the half-written temporary file, never the profile
    store.save_profile(_renamed(load_profile("dynamixel_xl330"), "after"), head)
    assert store.stale_temps(head) == []  # the next save cleans up
    assert store.read_profile(head).name == "after"


def test_a_damaged_profile_is_refused_and_points_at_the_backup(head: Path) -> None:
    store.save_profile(_renamed(load_profile("dynamixel_xl330"), "newer"), head)
    head.write_text(head.read_text()[:200])  # cut short by something other than us
    with pytest.raises(ProfileError, match=r"head\.yaml\.bak"):
        store.read_profile(head)


def test_schema_version_and_poses_are_validated_on_load(tmp_path: Path) -> None:
    data = load_profile("dynamixel_xl330").model_dump(mode="json", exclude_none=True)
    path = tmp_path / "h.yaml"
    path.write_text(yaml.safe_dump({**data, "schema_version": SCHEMA_VERSION + 1}))
    with pytest.raises(ProfileError, match="schema_version"):
        store.read_profile(path)
    path.write_text(yaml.safe_dump({**data, "poses": {"jawOpen": {"nose": 3.0}}}))
    with pytest.raises(ProfileError, match="nose"):
        store.read_profile(path)
    path.write_text(yaml.safe_dump({**data, "poses": {"jawOpen": {"jaw": 20.0}}}))
    assert store.read_profile(path).poses == {"jawOpen": {"jaw": 20.0}}

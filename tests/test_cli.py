"""The command line as a user meets it: real subprocesses, one-line errors, files written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from animaface.controller.trackio import write_track
from animaface.controller.track import Track


def animaface(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "animaface.sim", *args],
                          capture_output=True, text=True, timeout=120)


def test_retarget_writes_servo_csv(tmp_path: Path, small_track: Track) -> None:
    track = tmp_path / "track.csv"
    write_track(small_track, track)
    out = tmp_path / "servos.csv"
    res = animaface("retarget", str(track), "--head", "feetech_sts3215", "--out", str(out))
    assert res.returncode == 0, res.stderr
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    header = out.read_text().splitlines()[0].split(",")
    assert header == ["time", "jaw", "lip_upper", "lip_lower", "corner_left", "corner_right", "cheek_left", "cheek_right"]
    assert rows[0, 0] < 0  # compensation starts early
    assert np.ptp(rows[:, 1]) > 10  # the jaw moves


@pytest.mark.parametrize(
    "args,expect",
    [
        (["retarget", "missing.csv", "--out", "x.csv"], "missing.csv: track file not found"),
        (["retarget", "{track}", "--head", "nohead", "--out", "x.csv"], "'nohead' is neither a head profile file nor a shipped profile"),
        (["head", "check", "{bad}"], "servos[0] (jaw): min_deg"),
        (["track", "convert", "{track}", "x.json", "--to", "xml"], "--to 'xml': use one of csv, livelink, json"),
        (["calibrate", "range", "--head", "dynamixel_xl330"], "a shipped head cannot be calibrated in place"),
    ],
)
def test_user_mistakes_get_one_line_and_exit_2(tmp_path: Path, small_track: Track, args: list[str], expect: str) -> None:
    track = tmp_path / "track.csv"
    write_track(small_track, track)
    bad = tmp_path / "bad.yaml"
    bad.write_text((Path(__file__).parents[1] / "controller/heads/sim.yaml").read_text().replace("min_deg: -2", "min_deg: 40", 1))
    res = subprocess.run([sys.executable, "-m", "animaface.sim", *[a.format(track=track, bad=bad) for a in args]],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert expect in lines[0]


def test_track_convert_to_livelink(tmp_path: Path, small_track: Track) -> None:
    src = tmp_path / "t.csv"
    write_track(small_track, src)
    dst = tmp_path / "ll.csv"
    res = animaface("track", "convert", str(src), str(dst), "--to", "livelink", "--fps", "30")
    assert res.returncode == 0, res.stderr
    assert dst.read_text().startswith("Timecode,BlendShapeCount,EyeBlinkLeft")


def test_runtime_path_never_imports_torch(tmp_path: Path, small_track: Track) -> None:
    """Playback into the sim (retarget, SimBus, the CLI module) must run without torch."""
    code = (
        "import sys\n"
        "from animaface.controller import cli, playback, retarget, trackio\n"
        "from animaface.controller.profile import load_profile\n"
        "from animaface.controller.sample import synthesize_track\n"
        "from animaface.sim.session import run_sim\n"
        "run_sim(synthesize_track(), load_profile('sim'), None)\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr

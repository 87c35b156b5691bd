"""Track type, resampling and the three file formats, including every bad-input report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from animaface.controller.arkit import ARKIT_NAMES, LIVELINK_ROTATIONS, canonical_name, to_pascal
from animaface.controller.errors import TrackError
from animaface.controller.track import Track
from animaface.controller.trackio import read_track, write_track


def test_arkit_names_canonical_order() -> None:
    assert len(ARKIT_NAMES) == len(set(ARKIT_NAMES)) == 52
    assert ARKIT_NAMES[0] == "eyeBlinkLeft" and ARKIT_NAMES[-1] == "tongueOut"
    assert ARKIT_NAMES.index("jawOpen") + 1 == ARKIT_NAMES.index("mouthClose")
    assert ARKIT_NAMES.index("cheekPuff") < ARKIT_NAMES.index("tongueOut")
    assert canonical_name("JawOpen") == "jawOpen" and canonical_name("nope") is None


@pytest.mark.parametrize("fmt,suffix", [("csv", ".csv"), ("json", ".json"), ("livelink", ".csv")])
def test_round_trip(tmp_path: Path, small_track: Track, fmt: str, suffix: str) -> None:
    path = tmp_path / f"t{suffix}"
    write_track(small_track, path, fmt)  # type: ignore[arg-type]
    back = read_track(path)
    full = small_track.to_arkit52() if fmt == "livelink" else small_track
    assert back.names == full.names
    np.testing.assert_allclose(back.times, full.times, atol=1e-5)
    np.testing.assert_allclose(back.values, full.values, atol=2e-6)


def test_livelink_30fps_and_column_order_free(tmp_path: Path, small_track: Track) -> None:
    path = tmp_path / "take.csv"
    thirty = small_track.resample(30.0)
    write_track(thirty, path, "livelink", fps=30.0)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    # shuffle the blendshape columns: matching must be by name, not position
    order = [0, 1, *reversed(range(2, len(header)))]
    shuffled = [",".join(row.split(",")[i] for i in order) for row in lines]
    path.write_text("\n".join(shuffled) + "\n")
    back = read_track(path)
    assert back.fps == pytest.approx(30.0)
    np.testing.assert_allclose(back.channel("jawOpen"), thirty.channel("jawOpen"), atol=2e-6)
    np.testing.assert_allclose(back.channel("mouthPucker"), thirty.channel("mouthPucker"), atol=2e-6)


def test_livelink_header_has_rotations_and_count(tmp_path: Path, small_track: Track) -> None:
    path = tmp_path / "take.csv"
    write_track(small_track, path, "livelink", fps=60.0)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:2] == ["Timecode", "BlendShapeCount"]
    assert header[2:54] == [to_pascal(n) for n in ARKIT_NAMES]
    assert tuple(header[54:]) == LIVELINK_ROTATIONS
    first = path.read_text().splitlines()[1].split(",")
    assert first[0] == "00:00:00:00.000" and first[1] == "61"


def test_livelink_real_timecode_offset(tmp_path: Path) -> None:
    """A take starting at a wall-clock timecode starts at t = 0; frames up to 59 mean 60 fps."""
    names = ["JawOpen", "MouthClose"]
    rows = ["Timecode,BlendShapeCount," + ",".join(names)]
    for k in range(90):
        s, ff = divmod(k + 50, 60)
        rows.append(f"16:21:{s:02d}:{ff:02d}.000,2,{(k % 10) / 10:.2f},0")
    path = tmp_path / "take.csv"
    path.write_text("\n".join(rows))
    tr = read_track(path)
    assert tr.times[0] == 0.0
    assert tr.fps == pytest.approx(60.0)
    assert tr.duration_s == pytest.approx(89 / 60)


def test_resample_60_to_30_and_back(small_track: Track) -> None:
    thirty = small_track.resample(30.0)
    assert thirty.fps == pytest.approx(30.0)
    assert thirty.duration_s == pytest.approx(small_track.duration_s, abs=1 / 30)
    # a slow signal survives the round trip
    back = thirty.resample(60.0)
    err = np.abs(back.channel("jawOpen") - small_track.channel("jawOpen")[: back.n_frames])
    assert float(np.median(err)) < 0.02


def test_resample_explicit_times() -> None:
    tr = Track(np.array([0.0, 0.1, 0.35]), ("jawOpen",), np.array([[0.0], [1.0], [0.5]]))
    out = tr.resample(20.0)
    np.testing.assert_allclose(out.times, np.arange(8) * 0.05)
    assert out.channel("jawOpen")[2] == pytest.approx(1.0)


def _csv(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text,expect",
    [
        ("time,jawOpen,mouthSmil\n0,0.1,0.2\n", r"row 1, column 3 \('mouthSmil'\): not an ARKit.*did you mean 'mouthSmileLeft'"),
        ("jawOpen\n0.1\n", r"row 1: no 'time' column"),
        ("time,jawOpen\n0,0.1\n,0.2\n", r"row 3, column time: missing time"),
        ("time,jawOpen\n0,0.1\n0.2,0.2\n0.1,0.3\n", r"row 4, column time: 0.1 does not come after"),
        ("time,jawOpen\n0,0.1\n0.1,0.1\n0.1,0.3\n", r"row 4, column time"),
        ("time,jawOpen\n0,nan\n", r"row 2, column jawOpen: nan is not a finite number"),
        ("time,jawOpen\n0,1.7\n", r"row 2, column jawOpen: 1.7 is outside \[0, 1\]"),
        ("time,jawOpen\n0,-0.5\n", r"row 2, column jawOpen: -0.5 is outside"),
        ("time,jawOpen\n0,abc\n", r"row 2, column jawOpen: 'abc' is not a number"),
        ("time,jawOpen\n0,0.1,0.4\n", r"row 2: has 3 cells but the header has 2"),
        ("time,jawOpen,JawOpen\n0,0.1,0.1\n", r"column 3 \('JawOpen'\): blendshape jawOpen already given"),
        ("time,jawOpen\n", r"needs a header row and at least one frame"),
    ],
)
def test_csv_errors(tmp_path: Path, text: str, expect: str) -> None:
    path = _csv(tmp_path, text)
    with pytest.raises(TrackError, match=expect) as info:
        read_track(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    "rows,expect",
    [
        (["Timecode,BlendShapeCount,JawOpen", "00:00:00:00.000,1,0.1", "00:00:00:xx,1,0.1"], r"row 3, column Timecode: '00:00:00:xx' is not HH:MM:SS:FF.fff"),
        (["Timecode,BlendShapeCount,JawOpen,Blink", "00:00:00:00.000,1,0.1,0"], r"column 4 \('Blink'\)"),
        (["Timecode,BlendShapeCount,JawOpen", "00:00:00:01.000,1,0.1", "00:00:00:00.000,1,0.1"], r"row 3, column Timecode: .* does not come after"),
        (["Timecode,BlendShapeCount,JawOpen", "00:00:00:00.000,1,inf"], r"row 2, column JawOpen: inf is not a finite"),
    ],
)
def test_livelink_errors(tmp_path: Path, rows: list[str], expect: str) -> None:
    path = _csv(tmp_path, "\n".join(rows) + "\n")
    with pytest.raises(TrackError, match=expect):
        read_track(path)


def test_livelink_frame_beyond_rate(tmp_path: Path) -> None:
    path = _csv(tmp_path, "Timecode,BlendShapeCount,JawOpen\n00:00:00:00.000,1,0.1\n00:00:00:45.000,1,0.1\n")
    with pytest.raises(TrackError, match=r"row 3, column Timecode: frame 45 does not exist at 30 fps"):
        read_track(path, fps=30.0)


@pytest.mark.parametrize(
    "doc,expect",
    [
        ({"names": ["jawOpen", "jawOpn"], "frames": []}, r"names\[1\] \('jawOpn'\): not an ARKit.*did you mean 'jawOpen'"),
        ({"names": ["jawOpen"], "frames": [{"weights": [0.1]}]}, r"frames\[0\]: missing 'time'"),
        ({"names": ["jawOpen"], "frames": [{"time": 0.1, "weights": [0.1]}, {"time": 0.05, "weights": [0.1]}]}, r"frames\[1\].time: 0.05 does not come after"),
        ({"names": ["jawOpen"], "frames": [{"time": 0, "weights": [2]}]}, r"column jawOpen \(frames\[0\].weights\[0\]\): 2 is outside"),
        ({"names": ["jawOpen"], "frames": [{"time": 0, "weights": [0.1, 0.2]}]}, r"frames\[0\].weights: needs a list of 1"),
        ({"frames": []}, r"expected an object with 'names'"),
    ],
)
def test_json_errors(tmp_path: Path, doc: dict, expect: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(TrackError, match=expect):
        read_track(path)


def test_json_nan_and_syntax(tmp_path: Path) -> None:
    path = tmp_path / "nan.json"
    path.write_text('{"names": ["jawOpen"], "frames": [{"time": 0, "weights": [NaN]}]}')
    with pytest.raises(TrackError, match=r"nan.json: not valid JSON .*NaN and Infinity are not JSON numbers"):
        read_track(path)
    path.write_text("{not json")
    with pytest.raises(TrackError, match="not valid JSON"):
        read_track(path)


def test_missing_file_and_unknown_type(tmp_path: Path) -> None:
    with pytest.raises(TrackError, match="track file not found"):
        read_track(tmp_path / "nope.csv")
    other = tmp_path / "t.txt"
    other.write_text("x")
    with pytest.raises(TrackError, match=r"unknown track file type \.txt"):
        read_track(other)


def test_track_rejects_bad_values() -> None:
    with pytest.raises(TrackError, match="strictly increasing"):
        Track(np.array([0.0, 0.0]), ("jawOpen",), np.zeros((2, 1)))
    with pytest.raises(TrackError, match=r"within \[0, 1\]"):
        Track(np.array([0.0]), ("jawOpen",), np.array([[np.nan]]))
    with pytest.raises(TrackError, match="unknown blendshape"):
        Track(np.array([0.0]), ("jaw",), np.zeros((1, 1)))


def test_sample_holds_ends(small_track: Track) -> None:
    v = small_track.sample([-1.0, 100.0])
    np.testing.assert_allclose(v[0], small_track.values[0])
    np.testing.assert_allclose(v[1], small_track.values[-1])


@pytest.mark.parametrize("text,expect", [
    ("time,jawOpen\n0,0.1\n1e308,0.2\n", r"row 3, column time: 1e\+308 is not a time within a day"),
    ("time,jawOpen\n0,0.1\n0.01,0.2\n7200,0.3\n", r"row 4, column time: 7200 is 7199.99 s after .*split the take"),
    ("time,jawOpen\n-1e6,0.1\n", r"row 2, column time: -1e\+06 is not a time within a day"),
])
def test_implausible_times_are_refused_as_they_are_read(tmp_path: Path, text: str, expect: str) -> None:
    path = tmp_path / "typo.csv"
    path.write_text(text)
    with pytest.raises(TrackError, match=expect):
        read_track(path)


def test_a_json_track_nested_100000_deep_is_one_error_not_a_crash(tmp_path: Path) -> None:
    path = tmp_path / "deep.json"
    path.write_text('{"names": ["jawOpen"], "notes": ' + "[" * 100_000 + "]" * 100_000 + ', "frames": []}')
    with pytest.raises(TrackError, match="nested deeper than a track is"):
        read_track(path)


def test_tracks_are_read_in_chunks_that_join_to_the_whole(tmp_path: Path, small_track: Track) -> None:
    from animaface.controller.trackio import concat, iter_track

    for fmt, name in (("csv", "t.csv"), ("livelink", "ll.csv"), ("json", "t.json")):
        path = tmp_path / name
        write_track(small_track, path, fmt)  # type: ignore[arg-type]
        whole = read_track(path)
        parts = list(iter_track(path, rows=7))
        assert max(p.n_frames for p in parts) == 7 and len(parts) == -(-whole.n_frames // 7)
        joined = concat(parts)
        np.testing.assert_array_equal(joined.times, whole.times)
        np.testing.assert_array_equal(joined.values, whole.values)
        write_track(whole, tmp_path / f"whole_{name}", fmt)  # type: ignore[arg-type]
        write_track(iter(parts), tmp_path / f"parts_{name}", fmt)  # type: ignore[arg-type]
        assert (tmp_path / f"parts_{name}").read_bytes() == (tmp_path / f"whole_{name}").read_bytes()


@pytest.mark.parametrize("fps", ["1e9", "0", "-30", "nan"])
def test_absurd_frame_rates_are_one_line_errors(tmp_path: Path, small_track: Track, fps: str) -> None:
    from typer.testing import CliRunner

    from animaface.sim.cli import build_app

    src = tmp_path / "t.csv"
    write_track(small_track, src)
    result = CliRunner().invoke(build_app(), ["track", "convert", str(src), str(tmp_path / "o.csv"), "--fps", fps])
    assert isinstance(result.exception, TrackError) and "give a frame rate above 0" in str(result.exception)
    assert not (tmp_path / "o.csv").exists()

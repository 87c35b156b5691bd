"""Importers: Live Link Face takes (CSV + wav/mov, 60/30 fps, timecodes, L/R swap) and BEAT JSON,
round-tripped through the project's own writers, and their errors."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from animaface.controller.arkit import ARKIT_NAMES, LIVELINK_ROTATIONS, to_pascal
from animaface.controller.data.corpus import Corpus
from animaface.controller.data.importers import (TakeError, ffmpeg_exe, import_beat, import_livelink, import_takes,
                                                 load_audio, media_timecode)
from animaface.controller.data.phonemes import SILENCE, Segment
from animaface.controller.data.teacher import teacher_track
from animaface.controller.errors import TrackError
from animaface.controller.track import Track
from animaface.controller.trackio import write_track

DURATION = 2.0


def _segs() -> list[Segment]:
    spec = [(SILENCE, .3), ("P", .08), ("AA", .2), ("M", .08), ("UW", .25), ("F", .08), ("IY", .2), (SILENCE, .81)]
    out, t = [], 0.0
    for p, d in spec:
        out.append(Segment(p, t, t + d))
        t += d
    return out


@pytest.fixture(scope="module")
def face() -> Track:
    tr = teacher_track(_segs(), DURATION)
    values = tr.values.copy()
    values[:, ARKIT_NAMES.index("mouthLeft")] = np.linspace(0, 0.5, tr.n_frames)  # something asymmetric
    return Track(tr.times, tr.names, values)


@pytest.fixture(scope="module")
def wav(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("audio") / "take.wav"
    t = np.arange(int(DURATION * 48000)) / 48000
    sf.write(path, (0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32), 48000)  # 48 kHz: resampled on import
    return path


def _close(a: Track, b: Track, max_err: float, mean_err: float) -> None:
    assert a.n_frames == b.n_frames
    err = np.abs(a.values - b.values)
    assert float(err.max()) <= max_err and float(err.mean()) <= mean_err, (float(err.max()), float(err.mean()))


@pytest.mark.parametrize(("rate", "max_err"), [(60.0, 0.08), (30.0, 0.15)])
def test_livelink_round_trip(face: Track, wav: Path, tmp_path: Path, rate: float, max_err: float) -> None:
    csv = tmp_path / "take.csv"
    write_track(face, csv, "livelink", fps=rate)
    take = import_livelink(csv, wav, fps=100.0)
    assert take.source_fps == rate and take.offset_s == 0.0
    assert take.audio.size == int(DURATION * 16000)
    assert take.track.names == ARKIT_NAMES and take.track.fps == pytest.approx(100.0)
    _close(take.track, face, max_err, 0.005)


def test_swap_mouth_left_right(face: Track, wav: Path, tmp_path: Path) -> None:
    csv = tmp_path / "take.csv"
    write_track(face, csv, "livelink", fps=60.0)
    take = import_livelink(csv, wav, swap_lr=True)
    assert np.allclose(take.track.channel("mouthRight"), face.channel("mouthLeft"), atol=0.02)
    assert float(take.track.channel("mouthLeft").max()) == 0.0


def _livelink_at(face: Track, path: Path, start_s: float, rate: float = 60.0) -> None:
    """A Live Link CSV whose first frame carries the timecode `start_s` (as the app writes takes)."""
    resampled = face.resample(rate)
    header = ["Timecode", "BlendShapeCount", *(to_pascal(n) for n in ARKIT_NAMES), *LIVELINK_ROTATIONS]
    lines = [",".join(header)]
    for k, row in enumerate(resampled.values):
        frames = int(round(start_s * rate)) + k
        s, ff = divmod(frames, int(rate))
        lines.append(",".join([f"00:00:{s:02d}:{ff:02d}.000", "61", *(f"{v:.6f}" for v in row), *("0" for _ in LIVELINK_ROTATIONS)]))
    path.write_text("\n".join(lines) + "\n")


def test_mov_audio_and_timecodes_align_the_take(face: Track, wav: Path, tmp_path: Path) -> None:
    mov = tmp_path / "take.mov"
    subprocess.run([ffmpeg_exe(), "-v", "error", "-y", "-f", "lavfi", "-i", "color=c=black:s=32x32:r=30:d=3",
                    "-f", "lavfi", "-i", "sine=frequency=300:sample_rate=44100:duration=3", "-t", "3",
                    "-c:v", "mpeg4", "-c:a", "aac", "-timecode", "00:00:01:00", str(mov)], check=True)
    assert media_timecode(mov, 60.0) == pytest.approx(1.0)
    csv = tmp_path / "take.csv"
    _livelink_at(face, csv, start_s=1.5)  # the capture began 0.5 s after the recording
    take = import_livelink(csv, mov)
    assert take.offset_s == pytest.approx(0.5)
    assert take.audio.size == pytest.approx(3 * 16000, abs=1600)  # aac pads a little
    k0 = 50  # audio frame 50 at 100 fps = the capture's first frame
    jaw = take.track.channel("jawOpen")
    ref = face.channel("jawOpen")
    assert np.allclose(jaw[k0:k0 + 150], ref[:150], atol=0.06)
    assert np.all(jaw[:k0] == jaw[k0])  # before the capture: its first frame, held
    manual = import_livelink(csv, mov, offset_s=0.0)
    assert np.allclose(manual.track.channel("jawOpen")[:150], ref[:150], atol=0.06)


def test_beat_json_round_trip(face: Track, wav: Path, tmp_path: Path) -> None:
    js = tmp_path / "take.json"
    write_track(face.resample(30.0), js, "json")
    take = import_beat(js, wav, fps=100.0)
    _close(take.track, face, 0.15, 0.006)
    shifted = import_beat(js, wav, offset_s=0.25)
    assert np.allclose(shifted.track.channel("jawOpen")[25:125], take.track.channel("jawOpen")[:100], atol=1e-5)


def test_import_takes_writes_a_corpus(face: Track, wav: Path, tmp_path: Path) -> None:
    src = tmp_path / "takes"
    src.mkdir()
    write_track(face, src / "one.csv", "livelink", fps=60.0)
    sf.write(src / "one.wav", sf.read(wav)[0], 48000)
    write_track(face, src / "two.json", "json")
    sf.write(src / "two.flac", sf.read(wav)[0], 48000)
    summary = import_takes([src / "one.csv", src / "two.json"], tmp_path / "out", speaker="ann")
    assert summary["utterances"] == 2
    c = Corpus(tmp_path / "out")
    assert c.info["kind"] == "imported"
    for u in c.utterances():
        assert u.meta["speaker"] == "capture:ann" and u.track.n_frames == 201
        _close(u.track, face, 0.08, 0.005)


def test_importer_errors(face: Track, wav: Path, tmp_path: Path) -> None:
    csv = tmp_path / "take.csv"
    write_track(face, csv, "livelink", fps=60.0)
    with pytest.raises(TakeError, match="audio file not found"):
        import_livelink(csv, tmp_path / "nope.wav")
    with pytest.raises(TakeError, match="does not overlap"):
        import_livelink(csv, wav, offset_s=5.0)
    fake = tmp_path / "fake.wav"
    fake.write_text("not audio at all")
    with pytest.raises(TakeError, match="cannot read audio"):
        load_audio(fake)
    bad = tmp_path / "bad.csv"
    text = csv.read_text().splitlines()
    cells = text[3].split(",")
    cells[5] = "oops"
    bad.write_text("\n".join([*text[:3], ",".join(cells), *text[4:]]) + "\n")
    with pytest.raises(TrackError, match="row 4, column .*'oops' is not a number"):
        import_livelink(bad, wav)
    with pytest.raises(TakeError, match="no audio beside it"):
        import_takes([csv], tmp_path / "out")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(TakeError, match="not empty"):
        import_takes([csv], tmp_path / "full", audio=wav)
    plain = tmp_path / "plain.csv"
    write_track(face, plain, "csv")
    with pytest.raises(TakeError, match="no capture clock"):
        import_takes([plain], tmp_path / "o2", audio=wav)

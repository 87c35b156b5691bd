"""Forced alignment of real speech (CMU ARCTIC a0007) with pocketsphinx, and teacher tracks from it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

pytest.importorskip("pocketsphinx", reason="pip install pocketsphinx")

from animaface.controller.data.align import AlignError, Aligner, align_dir, normalise  # noqa: E402
from animaface.controller.data.corpus import Corpus  # noqa: E402
from animaface.controller.data.importers import load_audio  # noqa: E402
from animaface.controller.data.phonemes import BILABIALS, SILENCE, check_segments  # noqa: E402
from animaface.controller.data.teacher import teacher_track  # noqa: E402
from animaface.controller.data.timing import energy_db  # noqa: E402
from animaface.controller.trackio import read_track  # noqa: E402

DATA = Path(__file__).parent / "data"
WAV = DATA / "arctic_a0007.wav"
TEXT = (DATA / "arctic_a0007.txt").read_text()


@pytest.fixture(scope="module")
def aligner() -> Aligner:
    return Aligner()


@pytest.fixture(scope="module")
def audio() -> np.ndarray:
    return load_audio(WAV)


def test_arctic_words_in_order_and_inside_the_speech(aligner: Aligner, audio: np.ndarray) -> None:
    al = aligner.align(audio, TEXT)
    assert [w for w, _, _ in al.words] == normalise(TEXT)
    check_segments(al.segments)
    assert al.segments[0].phone == SILENCE and al.segments[-1].end == pytest.approx(4.0)
    starts = [a for _, a, _ in al.words]
    assert starts == sorted(starts)
    # the first word starts where the speech does (energy rises out of the leading silence)
    times, e = energy_db(audio, 16000)
    onset = float(times[np.flatnonzero(e > np.percentile(e, 99) - 20)[0]])
    assert abs(al.words[0][1] - onset) <= 0.06  # 10 ms frames, and the breath before the vowel
    assert al.words[-1][2] <= 3.6  # the recording ends with silence


def test_arctic_teacher_track_closes_on_the_p_of_superlative(aligner: Aligner, audio: np.ndarray) -> None:
    al = aligner.align(audio, TEXT)
    bilabials = [s for s in al.segments if s.phone in BILABIALS]
    assert [s.phone for s in bilabials] == ["P"]
    tr = teacher_track(al.segments, al.duration)
    k = int(round(bilabials[0].centre * 100))
    assert tr.channel("mouthClose")[k] >= tr.channel("jawOpen")[k] - 1e-3
    # /p/ closure is the quiet gap inside "superlative": the aligned P holds the quietest 20 ms near it
    times, e = energy_db(audio, 16000)
    sel = (times > bilabials[0].start - 0.03) & (times < bilabials[0].end + 0.03)
    quiet = float(times[sel][np.argmin(np.convolve(e[sel], np.ones(8) / 8, mode="same"))])
    assert bilabials[0].start - 0.02 <= quiet <= bilabials[0].end + 0.02


def test_words_outside_the_dictionary_get_a_pronunciation(aligner: Aligner, audio: np.ndarray) -> None:
    al = aligner.align(audio, TEXT.replace("superlative", "superlativo"))
    assert "superlativo" in [w for w, _, _ in al.words]


def test_align_dir_writes_a_corpus_and_csv_tracks(tmp_path: Path) -> None:
    src = tmp_path / "me"
    src.mkdir()
    shutil.copy(WAV, src / "take1.wav")
    shutil.copy(DATA / "arctic_a0007.txt", src / "take1.txt")
    shutil.copy(WAV, src / "lonely.wav")  # no transcript: skipped with a warning
    summary = align_dir(src, tmp_path / "out")
    assert summary["utterances"] == 1
    c = Corpus(tmp_path / "out")
    (u,) = list(c.utterances())
    assert u.meta["speaker"] == "user:me" and u.meta["text"].startswith("and you")
    assert u.track.n_frames == 401
    csv = read_track(tmp_path / "out" / "tracks" / "take1.csv")
    assert csv.n_frames == 401 and np.allclose(csv.channel("jawOpen"), u.track.channel("jawOpen"), atol=2e-3)


def test_align_dir_reads_speakers_and_can_leave_out_what_fails(tmp_path: Path) -> None:
    """speakers.tsv names each recording's speaker; --skip-failed leaves out (and lists) a recording
    that cannot be aligned instead of stopping, and without it the run stops with its name."""
    src = tmp_path / "mixed"
    src.mkdir()
    shutil.copy(WAV, src / "take1.wav")
    shutil.copy(DATA / "arctic_a0007.txt", src / "take1.txt")
    sf.write(src / "blip.wav", np.zeros(1000, np.float32), 16000)  # too short to align
    (src / "blip.txt").write_text("and\n")
    (src / "speakers.tsv").write_text("take1\tarctic:bdl\n")
    with pytest.raises(AlignError, match="blip.wav: the recording is too short"):
        align_dir(src, tmp_path / "stop")
    summary = align_dir(src, tmp_path / "out", skip_failed=True, csv_tracks=False)
    assert summary["utterances"] == 1 and summary["not_aligned"] == ["blip.wav"]
    (u,) = list(Corpus(tmp_path / "out").utterances())
    assert u.meta["speaker"] == "arctic:bdl"
    (src / "speakers.tsv").write_text("take1 without a tab\n")
    with pytest.raises(AlignError, match="speakers.tsv: line 1"):
        align_dir(src, tmp_path / "bad", skip_failed=True)


def test_alignment_errors_are_clear(aligner: Aligner, audio: np.ndarray, tmp_path: Path) -> None:
    with pytest.raises(AlignError, match="no words"):
        aligner.align(audio, " ... ")
    with pytest.raises(AlignError, match="too short"):
        aligner.align(audio[:1000], "and")
    with pytest.raises(AlignError, match="not a folder"):
        align_dir(tmp_path / "missing", tmp_path / "o")
    (tmp_path / "empty").mkdir()
    with pytest.raises(AlignError, match="no recording with a transcript"):
        align_dir(tmp_path / "empty", tmp_path / "o")

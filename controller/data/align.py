"""Forced alignment of real speech with pocketsphinx, so a user's own recordings get teacher tracks.

pocketsphinx's wheel ships the en-us acoustic model and the CMU dictionary. Given a recording
and what it says, it finds when each word and phone was spoken (10 ms frames); the teacher
turns the phones into a track. Words the dictionary lacks get a pronunciation from espeak-ng
(its phonemes mapped to ARPAbet), so names and rare words do not stop an alignment.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from animaface.controller.arkit import ARKIT_NAMES
from animaface.controller.data.engines import SAMPLE_RATE, EngineError, Engines
from animaface.controller.data.phonemes import SILENCE, Segment, segments_from_starts, to_arpabet, to_records
from animaface.controller.data.teacher import TeacherParams, teacher_track
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

TRANSCRIPT_SUFFIXES: tuple[str, ...] = (".txt", ".lab")
_FRAME_S = 0.01  # pocketsphinx's frame rate is 100 per second
_PAD_S = 0.3


class AlignError(AnimafaceError):
    """A recording or transcript that cannot be aligned."""


@dataclass(frozen=True)
class Alignment:
    """Words (text, start, end) and ARPAbet phones covering the whole recording."""

    words: list[tuple[str, float, float]]
    segments: list[Segment]
    duration: float


def normalise(text: str) -> list[str]:
    """Transcript → dictionary words: lower case, letters and apostrophes only."""
    return [w.strip("'") for w in re.sub(r"[^a-z' ]+", " ", text.lower().replace("-", " ")).split() if w.strip("'")]


class Aligner:
    """A pocketsphinx decoder in alignment mode (one per process: loading the model takes ~0.4 s)."""

    def __init__(self) -> None:
        try:
            from pocketsphinx import Decoder
        except ImportError:
            raise AlignError("alignment needs pocketsphinx: pip install pocketsphinx") from None
        self._decoder = Decoder(samprate=SAMPLE_RATE, loglevel="ERROR")
        self._engines: Engines | None = None

    def _pronounce(self, word: str) -> str | None:
        """ARPAbet for a word the dictionary lacks, from espeak-ng's phoneme events."""
        if self._engines is None:
            self._engines = Engines(("espeak",))
        try:
            syn = self._engines.synthesize(word, "espeak:en-us")
        except EngineError:
            return None
        phones = ["AH" if s.phone == "AX" else s.phone for s in syn.segments if s.phone != SILENCE]  # sphinx has no AX
        return " ".join(phones) if phones else None

    def _check_words(self, words: list[str]) -> None:
        missing = [w for w in words if self._decoder.lookup_word(w) is None]
        for w in dict.fromkeys(missing):
            pron = self._pronounce(w)
            if pron is None:
                raise AlignError(f"cannot pronounce {w!r}: not in the dictionary and espeak-ng is not installed")
            log.info("pronouncing %r as %s (espeak-ng)", w, pron)
            try:
                self._decoder.add_word(w, pron, True)
            except RuntimeError:
                raise AlignError(f"cannot add {w!r} ({pron}) to the pocketsphinx dictionary") from None

    def align(self, audio: np.ndarray, transcript: str) -> Alignment:
        """Align 16 kHz mono audio to its transcript."""
        words = normalise(transcript)
        if not words:
            raise AlignError("the transcript has no words")
        duration = audio.size / SAMPLE_RATE
        if duration < 0.2:
            raise AlignError(f"the recording is too short to align ({duration:.2f} s)")
        self._check_words(words)
        # pocketsphinx fails ("does not match the grammar") when speech runs to the very edge of
        # the recording, as TTS output does: give it some silence at both ends, then undo the shift.
        pad = int(_PAD_S * SAMPLE_RATE)
        padded = np.concatenate([np.zeros(pad), np.asarray(audio, np.float64), np.zeros(pad)])
        pcm = (np.clip(padded, -1, 1) * 32767).astype("<i2").tobytes()
        result = self._run(pcm, words)
        out_words: list[tuple[str, float, float]] = []
        starts: list[tuple[str | None, float]] = []
        for w in result:
            name = re.sub(r"\(\d+\)$", "", w.name)
            if name not in ("<sil>", "<s>", "</s>", "[NOISE]"):
                out_words.append((name, round(max(w.start * _FRAME_S - _PAD_S, 0.0), 3),
                                  round(min((w.start + w.duration) * _FRAME_S - _PAD_S, duration), 3)))
            for ph in w:
                t = round(min(max(ph.start * _FRAME_S - _PAD_S, 0.0), duration), 3)
                starts.append((to_arpabet(ph.name, "sphinx"), t))
        if not out_words:
            raise AlignError("pocketsphinx aligned no words; check the transcript matches the audio")
        return Alignment(out_words, segments_from_starts(starts, duration), duration)

    def _run(self, pcm: bytes, words: list[str]) -> object:
        d = self._decoder
        try:
            d.set_align_text(" ".join(words))
            d.start_utt()
            d.process_raw(pcm, full_utt=True)
            d.end_utt()
            d.set_alignment()
            d.start_utt()
            d.process_raw(pcm, full_utt=True)
            d.end_utt()
            result = d.get_alignment()
        except RuntimeError as err:
            raise AlignError(f"pocketsphinx could not align it ({err}); check the transcript matches the audio") from None
        if result is None:
            raise AlignError("pocketsphinx found no alignment; check the transcript matches the audio")
        return result


def find_pairs(audio_dir: Path) -> list[tuple[Path, Path]]:
    """(audio, transcript) pairs in a folder: the transcript has the audio's name, .txt or .lab."""
    from animaface.controller.data.importers import AUDIO_SUFFIXES

    if not audio_dir.is_dir():
        raise AlignError(f"{audio_dir}: not a folder; give the folder that holds the recordings and their .txt transcripts")
    pairs, lonely = [], []
    for p in sorted(audio_dir.iterdir()):
        if p.suffix.lower() not in AUDIO_SUFFIXES or not p.is_file():
            continue
        text = next((p.with_suffix(s) for s in TRANSCRIPT_SUFFIXES if p.with_suffix(s).is_file()), None)
        if text is None:
            lonely.append(p.name)
        else:
            pairs.append((p, text))
    if lonely:
        log.warning("no transcript beside %s (add NAME.txt); skipped", ", ".join(lonely))
    if not pairs:
        raise AlignError(f"{audio_dir}: no recording with a transcript beside it (e.g. take1.wav + take1.txt)")
    return pairs


def read_speakers(audio_dir: Path) -> dict[str, str]:
    """NAME → speaker from the folder's optional speakers.tsv (`animaface data real` writes one)."""
    path = audio_dir / "speakers.tsv"
    if not path.is_file():
        return {}
    out = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        name, sep, who = line.partition("\t")
        if not sep or not who.strip():
            raise AlignError(f"{path}: line {n}: expected 'NAME<tab>SPEAKER'")
        out[name.strip()] = who.strip()
    return out


def align_dir(audio_dir: str | Path, out: str | Path, fps: float = 100.0, speaker: str | None = None,
              csv_tracks: bool = True, skip_failed: bool = False) -> dict[str, object]:
    """Align every recording in a folder and store the corpus (and a CSV teacher track per file).
    `skip_failed`: log and leave out a recording pocketsphinx cannot align instead of stopping."""
    from animaface.controller.data.corpus import Item
    from animaface.controller.data.importers import load_audio, store_items
    from animaface.controller.data.splits import SplitAssigner
    from animaface.controller.trackio import write_track

    src, dst = Path(audio_dir), Path(out)
    pairs = find_pairs(src)
    if dst.exists() and any(dst.iterdir()):
        raise AlignError(f"{dst}: the folder is not empty; give --out a new or empty folder")
    who = f"user:{speaker or src.resolve().name}"
    speakers = read_speakers(src) if speaker is None else {}
    aligner = Aligner()
    assign = SplitAssigner.create(())
    params = TeacherParams(fps=fps)
    items: list[Item] = []
    failed: list[str] = []
    for k, (audio_path, text_path) in enumerate(pairs):
        audio = load_audio(audio_path)
        text = text_path.read_text(encoding="utf-8", errors="replace").strip()
        try:
            al = aligner.align(audio, text)
        except AlignError as err:
            if not skip_failed:
                raise AlignError(f"{audio_path}: {err}") from None
            log.warning("%s: left out: %s", audio_path, err)
            failed.append(audio_path.name)
            aligner = Aligner()  # a failed search can leave the decoder mid-utterance
            continue
        track = teacher_track(al.segments, al.duration, params)
        spk = speakers.get(audio_path.stem, who)
        if csv_tracks:
            write_track(track, dst / "tracks" / f"{audio_path.stem}.csv")
        meta = {"id": f"a{k:05d}-{audio_path.stem}", "split": assign(spk), "shard": "", "row": 0, "engine": "human",
                "voice": spk, "speaker": spk, "text": text, "source": str(audio_path), "duration": round(al.duration, 4),
                "frames": track.n_frames, "fps": fps, "words": [[w, round(a, 3), round(b, 3)] for w, a, b in al.words],
                "phonemes": to_records(al.segments)}
        items.append(Item(meta, audio, track))
    if not items:
        raise AlignError(f"{src}: no recording could be aligned")
    header: dict[str, object] = {"format": 1, "kind": "aligned", "sample_rate": SAMPLE_RATE, "fps": fps,
                                 "names": list(ARKIT_NAMES)}
    if failed:
        header["not_aligned"] = failed
    summary = store_items(dst, header, items)
    return {**summary, "not_aligned": failed}

"""Training and test pairs: what the model learns from, in one shape whatever their source.

An `Utterance` is (id, voice, 16 kHz audio, blendshape track, optional phone times). The trainer
and the evaluation take any iterable of them, so the corpus (a data issue of its own) only has to
produce these. Until it lands, `synthetic_utterances` makes pairs from the toy formant
synthesiser in animaface.controller.sample, whose mouth tracks are exact by construction, with
"voices" that differ in pitch and formant scale, rate, noise and gain. `read_pair_dir` reads a
folder of audio files with same-named track files beside them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from animaface.controller.errors import AnimafaceError
from animaface.controller.sample import SAMPLE_RATE, synthesize_audio, synthesize_track
from animaface.controller.track import Track
from scipy.signal import resample_poly

log = logging.getLogger(__name__)

#: Model frame rate: frame k is at k·10 ms, the same clock as the features.
FPS = 100.0
HOP = 160

Phones = tuple[tuple[str, float, float], ...]


@dataclass(frozen=True, eq=False)
class Utterance:
    """One training or test pair. `phones` (label, start s, end s) feeds the closure metrics."""

    uid: str
    voice: str
    audio: np.ndarray  # float32, 16 kHz mono
    track: Track
    phones: Phones | None = None

    @property
    def n_frames(self) -> int:
        """Feature frames in the audio: the model produces one blendshape frame per feature frame."""
        return int(self.audio.size // HOP)


def frame_targets(track: Track, n_frames: int) -> np.ndarray:
    """The track as (n_frames, 52) float32 on the model clock (frame k at k·10 ms), ends held."""
    full = track.to_arkit52()
    return full.sample(np.arange(n_frames) / FPS).astype(np.float32)


@dataclass(frozen=True)
class Voice:
    """A synthetic speaker: `shift` scales pitch and formants together (vocal tract length)."""

    name: str
    shift: float = 1.0  # 0.8 deep … 1.4 child-like
    rate: float = 1.0  # phone-duration multiplier
    noise_db: float = -60.0  # white-noise level relative to full scale
    gain_db: float = -3.0
    tilt: float = 0.0  # first-order spectral tilt, -0.5 … 0.5


#: Voices for toy pairs. Training uses TRAIN_VOICES; tests and evaluations hold out TEST_VOICES.
TRAIN_VOICES: tuple[Voice, ...] = (
    Voice("toy_low", 0.85, 1.0, -55, -6, 0.2),
    Voice("toy_mid", 1.0, 0.9, -60, -3, 0.0),
    Voice("toy_high", 1.2, 1.1, -50, -9, -0.2),
    Voice("toy_child", 1.35, 1.0, -58, -4, 0.1),
)
TEST_VOICES: tuple[Voice, ...] = (
    Voice("toy_test_a", 0.93, 1.05, -52, -5, 0.3),
    Voice("toy_test_b", 1.27, 0.95, -57, -2, -0.3),
)

_CONSONANTS = ("m", "b", "p", "w")
_VOWELS = ("a", "e", "i", "o", "u")


def random_script(rng: np.random.Generator, syllables: tuple[int, int] = (4, 9),
                  rate: float = 1.0) -> tuple[tuple[str, float], ...]:
    """A babble of CV syllables with pauses, from sample.PHONES: varied so every pairing occurs."""
    out: list[tuple[str, float]] = [("_", float(rng.uniform(0.15, 0.4)))]
    for _ in range(int(rng.integers(syllables[0], syllables[1] + 1))):
        if rng.random() < 0.85:
            out.append((str(rng.choice(_CONSONANTS)), float(rng.uniform(0.06, 0.12)) * rate))
        out.append((str(rng.choice(_VOWELS)), float(rng.uniform(0.12, 0.32)) * rate))
        if rng.random() < 0.2:
            out.append(("_", float(rng.uniform(0.1, 0.35))))
    out.append(("_", float(rng.uniform(0.2, 0.4))))
    return tuple(out)


def script_phones(script: Sequence[tuple[str, float]]) -> Phones:
    """(label, start, end) for each phone of a script."""
    out, t = [], 0.0
    for name, dur in script:
        out.append((name, t, t + dur))
        t += dur
    return tuple(out)


def _voiced(script: tuple[tuple[str, float], ...], voice: Voice, rng: np.random.Generator, seed: int) -> np.ndarray:
    """Synthesise `script` in `voice`: stretched by `shift`, then resampled back (all frequencies × shift)."""
    stretched = tuple((p, d * voice.shift) for p, d in script)
    x = synthesize_audio(stretched, seed=seed).astype(np.float64)
    ratio = Fraction(voice.shift).limit_denominator(50)
    x = resample_poly(x, ratio.denominator, ratio.numerator)
    n = int(round(sum(d for _, d in script) * SAMPLE_RATE))
    x = np.pad(x, (0, max(0, n - x.size)))[:n]
    if voice.tilt:
        x = x + voice.tilt * np.concatenate([[0.0], np.diff(x)]) * 4.0
    x = x / (np.max(np.abs(x)) + 1e-9) * 10 ** (voice.gain_db / 20)
    x = x + rng.normal(0.0, 10 ** (voice.noise_db / 20), x.size)
    return np.clip(x, -1, 1).astype(np.float32)


def synthetic_utterance(voice: Voice, seed: int) -> Utterance:
    """One toy pair in `voice`; the same (voice, seed) always gives the same pair."""
    rng = np.random.default_rng([seed, int(voice.shift * 1000)])
    script = random_script(rng, rate=voice.rate)
    audio = _voiced(script, voice, rng, seed)
    track = synthesize_track(script, fps=FPS)
    return Utterance(f"{voice.name}_{seed:05d}", voice.name, audio, track, script_phones(script))


def synthetic_utterances(n: int, voices: Sequence[Voice] = TRAIN_VOICES, seed: int = 0) -> list[Utterance]:
    """`n` toy pairs spread over `voices` round-robin, deterministic for `seed`."""
    return [synthetic_utterance(voices[i % len(voices)], seed * 100_003 + i) for i in range(n)]


def every_nth_split(utts: Sequence[Utterance], n: int = 10) -> tuple[list[Utterance], list[Utterance]]:
    """The speaker-agnostic paper's split: every n-th utterance (per voice) to validation, the rest to training."""
    train: list[Utterance] = []
    val: list[Utterance] = []
    count: dict[str, int] = {}
    for u in utts:
        k = count.get(u.voice, 0)
        count[u.voice] = k + 1
        (val if k % n == n - 1 else train).append(u)
    if not val and train:
        val.append(train.pop())
    return train, val


_AUDIO_EXT = (".wav", ".flac", ".mp3", ".ogg")
_TRACK_EXT = (".csv", ".json")


def read_pair_dir(root: str | Path) -> Iterator[Utterance]:
    """Pairs from a folder: AUDIO (wav/flac/mp3/ogg) + same-stem track (.csv/.json) beside it.

    The voice is the first folder below `root` (or 'default' for files directly in it). An
    optional same-stem `.phones` file holds `label start end` lines (seconds) for the closure
    metrics. Files without a track are skipped with a log line.
    """
    from animaface.controller.audio import load_audio
    from animaface.controller.trackio import read_track

    base = Path(root)
    if not base.is_dir():
        raise AnimafaceError(f"{base}: data folder not found (give a folder of audio files with tracks "
                             "beside them, or 'synthetic:N')")
    found = 0
    for audio_path in sorted(p for p in base.rglob("*") if p.suffix.lower() in _AUDIO_EXT):
        track_path = next((audio_path.with_suffix(e) for e in _TRACK_EXT if audio_path.with_suffix(e).is_file()), None)
        if track_path is None:
            log.info("%s: no track beside it, skipped", audio_path)
            continue
        rel = audio_path.relative_to(base)
        voice = rel.parts[0] if len(rel.parts) > 1 else "default"
        phones_path = audio_path.with_suffix(".phones")
        phones = _read_phones(phones_path) if phones_path.is_file() else None
        found += 1
        yield Utterance(str(rel.with_suffix("")), voice, load_audio(audio_path), read_track(track_path), phones)
    if not found:
        raise AnimafaceError(f"{base}: no audio file with a track beside it (same name, .csv or .json)")


def _read_phones(path: Path) -> Phones:
    rows = []
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            rows.append((parts[0], float(parts[1]), float(parts[2])))
        except (IndexError, ValueError):
            raise AnimafaceError(f"{path}: line {i}: expected 'label start end' (seconds)") from None
    return tuple(rows)


def write_phones(phones: Phones, path: str | Path) -> None:
    """The `.phones` side file that `read_pair_dir` reads."""
    Path(path).write_text("".join(f"{p} {a:.4f} {b:.4f}\n" for p, a, b in phones), encoding="utf-8")


def load_data(spec: str, seed: int = 0) -> list[Utterance]:
    """A data spec from the command line: a pair folder, 'synthetic:N' (training voices) or
    'synthetic-test:N' (held-out voices)."""
    for prefix, voices in (("synthetic-test:", TEST_VOICES), ("synthetic:", TRAIN_VOICES)):
        if spec.startswith(prefix):
            try:
                n = int(spec[len(prefix):])
            except ValueError:
                raise AnimafaceError(f"--data {spec!r}: expected {prefix}N with N a whole number") from None
            if n < 1:
                raise AnimafaceError(f"--data {spec!r}: N must be at least 1")
            return synthetic_utterances(n, voices, seed)
    corpus = _corpus_spec(spec)
    if corpus is not None:
        return corpus_utterances(*corpus)
    return list(read_pair_dir(spec))


def _corpus_spec(spec: str) -> tuple[Path, str | None] | None:
    """'DIR' or 'DIR:SPLIT' naming a corpus made by `animaface data synth` (it has a corpus.json)."""
    root, _, split = spec.rpartition(":")
    if root and split in ("train", "val", "test") and (Path(root) / "corpus.json").is_file():
        return Path(root), split
    if (Path(spec) / "corpus.json").is_file():
        return Path(spec), None
    return None


def corpus_utterances(root: Path, split: str | None) -> list[Utterance]:
    """A synthetic corpus's utterances (one split, or all) as training pairs with their phones."""
    from animaface.controller.data.corpus import Corpus

    out = []
    for u in Corpus(root).utterances(split):
        phones = tuple((seg.phone, seg.start, seg.end) for seg in u.phonemes)
        out.append(Utterance(u.id, str(u.meta.get("voice", "?")), u.audio, u.track, phones or None))
    return out


def check_utterances(utts: Iterable[Utterance]) -> list[Utterance]:
    """Materialise and sanity-check a data source: clear errors before a long training run."""
    out = list(utts)
    if not out:
        raise AnimafaceError("the data source gave no utterances")
    for u in out:
        if u.n_frames < 10:
            raise AnimafaceError(f"utterance {u.uid}: shorter than 0.1 s of audio")
    return out


"""Reading what users bring: audio in any container, Live Link Face takes, BEAT-style JSON.

A take becomes one utterance of a corpus (same layout as the synthetic one): its audio at
16 kHz mono and its blendshapes resampled onto the model's frame grid (frame k at k/fps of
the audio), so captured faces and synthetic ones train the same way. Track files are read by
`animaface.controller.trackio`, which reports bad rows and columns; this module adds the audio
and the alignment between the two.
"""

from __future__ import annotations

import csv
import logging
import re
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from animaface.controller.arkit import ARKIT_NAMES
from animaface.controller.data.engines import SAMPLE_RATE, to_16k
from animaface.controller.errors import AnimafaceError, TrackError
from animaface.controller.track import Track
from animaface.controller.trackio import read_json, read_livelink

log = logging.getLogger(__name__)

AUDIO_SUFFIXES: tuple[str, ...] = (".wav", ".flac", ".ogg", ".mp3", ".m4a", ".aac", ".mov", ".mp4", ".aiff", ".aif")
_SOUNDFILE_SUFFIXES = {".wav", ".flac", ".ogg", ".aiff", ".aif"}
_TIMECODE = re.compile(r"timecode\s*:\s*(\d+):(\d{2}):(\d{2})[:;.](\d{2})")
_VIDEO_FPS = re.compile(r"Video:.*?(\d+(?:\.\d+)?) fps")


class TakeError(AnimafaceError):
    """A take, its audio or their alignment that cannot be used."""


def ffmpeg_exe() -> str:
    """The ffmpeg program (imageio-ffmpeg's own binary, which the project installs)."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise TakeError("reading this audio needs ffmpeg: pip install imageio-ffmpeg") from None
    return str(imageio_ffmpeg.get_ffmpeg_exe())


def load_audio(path: str | Path) -> np.ndarray:
    """Any audio (or a video's sound track) as 16 kHz mono float32: soundfile first, then ffmpeg."""
    p = Path(path)
    if not p.is_file():
        raise TakeError(f"{p}: audio file not found")
    if p.suffix.lower() in _SOUNDFILE_SUFFIXES:
        try:
            audio, rate = sf.read(p, dtype="float32", always_2d=True)
            return to_16k(audio.mean(axis=1), int(rate))
        except (RuntimeError, sf.LibsndfileError):  # type: ignore[attr-defined]
            pass  # e.g. a compressed WAV: let ffmpeg try
    cmd = [ffmpeg_exe(), "-v", "error", "-nostdin", "-i", str(p), "-vn", "-ac", "1", "-ar", str(SAMPLE_RATE),
           "-f", "f32le", "-"]
    done = subprocess.run(cmd, capture_output=True, check=False)
    if done.returncode != 0 or not done.stdout:
        why = done.stderr.decode("utf-8", "replace").strip().splitlines()
        raise TakeError(f"{p}: cannot read audio ({why[-1] if why else 'no audio stream'}); "
                           "use wav, flac, mp3, m4a or a mov/mp4 with sound")
    return np.frombuffer(done.stdout, dtype="<f4").astype(np.float32)


def media_timecode(path: str | Path, fps: float) -> float | None:
    """The start timecode a recording carries (Live Link Face .mov files do), in seconds at `fps`."""
    p = Path(path)
    if p.suffix.lower() not in (".mov", ".mp4", ".m4a"):
        return None
    done = subprocess.run([ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", str(p)], capture_output=True, check=False)
    text = done.stderr.decode("utf-8", "replace")
    m = _TIMECODE.search(text)
    if not m:
        return None
    rate = _VIDEO_FPS.search(text)
    frames_per_s = float(rate.group(1)) if rate else fps  # timecode frames count at the video's rate
    h, mi, s, ff = (int(g) for g in m.groups())
    return h * 3600 + mi * 60 + s + ff / frames_per_s


def _first_timecode(path: Path, fps: float) -> float:
    """The Live Link CSV's first Timecode, in seconds (read_livelink makes the track start at 0)."""
    with path.open(newline="", encoding="utf-8-sig") as f:
        rows = csv.reader(f)
        header = next(rows)
        col = [h.strip() for h in header].index("Timecode")
        first = next(rows)[col]
    m = re.match(r"^(\d+):(\d{2}):(\d{2})[:;.](\d+(?:\.\d+)?)$", first.strip())
    if not m:
        raise TrackError(f"{path}: row 2, column Timecode: {first!r} is not HH:MM:SS:FF.fff")
    h, mi, s, ff = m.groups()
    return int(h) * 3600 + int(mi) * 60 + int(s) + float(ff) / fps


def swap_mouth_lr(track: Track) -> Track:
    """mouthLeft ↔ mouthRight (some Live Link Face versions export the two swapped)."""
    names = tuple({"mouthLeft": "mouthRight", "mouthRight": "mouthLeft"}.get(n, n) for n in track.names)
    return Track(track.times, names, track.values)


def to_model_grid(track: Track, duration: float, fps: float) -> Track:
    """The track on the model's frames (k/fps, 0 ≤ k/fps ≤ duration) with all 52 channels.

    Going down in rate it box-filters first (Track.resample); outside the take's span the
    face holds the take's first or last frame.
    """
    full = track.to_arkit52()
    src = full.fps
    if src is not None and src > fps * 1.5:
        full = full.resample(fps)
    n = int(round(duration * fps)) + 1
    times = np.arange(n) / fps
    return Track(times, ARKIT_NAMES, np.clip(full.sample(times), 0.0, 1.0))


@dataclass(frozen=True)
class Take:
    """An imported capture: 16 kHz audio and the face on the model's frame grid."""

    name: str
    audio: np.ndarray
    track: Track
    offset_s: float  # audio time of the capture's first frame
    source_fps: float | None


def import_livelink(csv_path: str | Path, audio_path: str | Path, fps: float = 100.0, take_fps: float | None = None,
                    swap_lr: bool = False, offset_s: float | None = None) -> Take:
    """A Live Link Face take (CSV + its .wav or .mov): the CSV's frames placed on the audio's clock.

    The offset between them is, in order: `offset_s` if given; the difference of the CSV's
    first Timecode and the .mov's start timecode when the recording has one; else 0 (the
    capture and the recording started together, as the app records them).
    """
    path = Path(csv_path)
    if not path.is_file():
        raise TakeError(f"{path}: take file not found")
    track = read_livelink(path, take_fps)
    rate = take_fps or (60.0 if (track.fps or 60.0) > 45 else 30.0)
    if swap_lr:
        track = swap_mouth_lr(track)
    audio = load_audio(audio_path)
    if offset_s is None:
        tc = media_timecode(audio_path, rate)
        offset_s = _first_timecode(path, rate) - tc if tc is not None else 0.0
        if tc is not None:
            log.info("%s: aligned by timecode, capture starts %.3f s into the audio", path, offset_s)
    duration = audio.size / SAMPLE_RATE
    if offset_s >= duration or offset_s + track.duration_s <= 0:
        raise TakeError(f"{path}: the capture ({track.duration_s:.2f} s from {offset_s:+.2f} s) does not overlap "
                           f"its audio ({duration:.2f} s); check the files or pass --offset")
    return Take(path.stem, audio, to_model_grid(track.shifted(offset_s), duration, fps), offset_s, rate)


def import_beat(json_path: str | Path, audio_path: str | Path, fps: float = 100.0, offset_s: float = 0.0) -> Take:
    """A BEAT-style JSON track (times in seconds of its audio) with its audio."""
    path = Path(json_path)
    if not path.is_file():
        raise TakeError(f"{path}: take file not found")
    track = read_json(path)
    audio = load_audio(audio_path)
    duration = audio.size / SAMPLE_RATE
    shifted = track.shifted(offset_s)
    if shifted.times[0] >= duration or shifted.times[-1] <= 0:
        raise TakeError(f"{path}: the track ({track.times[0]:.2f}–{track.times[-1]:.2f} s) lies outside its "
                           f"audio (0–{duration:.2f} s); pass --offset")
    return Take(path.stem, audio, to_model_grid(shifted, duration, fps), offset_s, track.fps)


def find_audio(take: Path) -> Path:
    """The recording beside a take: same name, any audio or video suffix."""
    for suffix in AUDIO_SUFFIXES:
        for cand in (take.with_suffix(suffix), take.with_suffix(suffix.upper())):
            if cand.is_file():
                return cand
    raise TakeError(f"{take}: no audio beside it ({take.stem}.wav, .mov, …); pass it with --audio")


def import_takes(takes: Sequence[Path], out: Path, fps: float = 100.0, audio: Path | None = None,
                 fmt: str | None = None, take_fps: float | None = None, swap_lr: bool = False,
                 offset_s: float | None = None, speaker: str = "user") -> dict[str, object]:
    """Import takes into a new corpus folder (one utterance each); returns its summary."""
    from animaface.controller.data.corpus import Item
    from animaface.controller.data.splits import SplitAssigner
    from animaface.controller.trackio import detect_format

    if audio is not None and len(takes) > 1:
        raise TakeError("--audio names one recording; with several takes, put each take's audio beside it")
    if out.exists() and any(out.iterdir()):
        raise TakeError(f"{out}: the folder is not empty; give --out a new or empty folder")
    assign = SplitAssigner.create(())
    items: list[Item] = []
    for k, take_path in enumerate(takes):
        kind = fmt or detect_format(take_path)
        rec = audio or find_audio(take_path)
        if kind == "livelink":
            take = import_livelink(take_path, rec, fps, take_fps, swap_lr, offset_s)
        elif kind == "json":
            take = import_beat(take_path, rec, fps, offset_s or 0.0)
        else:
            raise TakeError(f"{take_path}: a {kind} track has no capture clock; import Live Link Face CSV or BEAT JSON")
        split = assign(speaker)
        meta = {"id": f"i{k:05d}-{take.name}", "split": split, "shard": "", "row": 0, "engine": "capture",
                "voice": f"capture:{speaker}", "speaker": f"capture:{speaker}", "text": "", "source": str(take_path),
                "audio_source": str(rec), "offset_s": round(take.offset_s, 4), "source_fps": take.source_fps,
                "duration": round(take.audio.size / SAMPLE_RATE, 4), "frames": take.track.n_frames, "fps": fps,
                "phonemes": []}
        items.append(Item(meta, take.audio, take.track))
    header = {"format": 1, "kind": "imported", "sample_rate": SAMPLE_RATE, "fps": fps, "names": list(ARKIT_NAMES)}
    return store_items(out, header, items)


def store_items(out: Path, header: dict[str, object], items: Sequence[object], shard_size: int = 25) -> dict[str, object]:
    """Write utterances (corpus.Item) into shards by split, with the manifest and corpus.json."""
    from animaface.controller.data.corpus import Item, finish_corpus, write_lines, write_shard

    (out / "shards").mkdir(parents=True, exist_ok=True)
    by_split: dict[str, list[Item]] = {}
    for it in items:
        assert isinstance(it, Item)
        by_split.setdefault(str(it.meta["split"]), []).append(it)
    names: list[str] = []
    for split, group in by_split.items():
        for k in range(0, len(group), shard_size):
            name = f"{split}-{k // shard_size:05d}"
            chunk = group[k:k + shard_size]
            metas = []
            for row, it in enumerate(chunk):
                it.meta["shard"], it.meta["row"] = name, row
                metas.append(it.meta)
            write_shard(out / "shards" / f"{name}.npz", chunk)
            write_lines(out / "shards" / f"{name}.jsonl", metas)
            names.append(name)
    return finish_corpus(out, header, names)

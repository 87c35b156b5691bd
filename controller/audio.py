"""Audio in: any file a user has, as 16 kHz mono float32.

soundfile reads wav, flac, ogg and mp3 directly; anything else (m4a, mov, mp4, …) is decoded by
the ffmpeg binary that imageio-ffmpeg ships. Stereo is mixed down and other rates resampled
with a polyphase filter, so every part of the pipeline can assume one format.
"""

from __future__ import annotations

import logging
import subprocess
from fractions import Fraction
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy.signal import resample_poly

from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

SAMPLE_RATE = 16_000


class AudioError(AnimafaceError):
    """Audio that cannot be read or used."""


def to_mono_16k(samples: np.ndarray, rate: int) -> np.ndarray:
    """Mix down to mono and resample to 16 kHz; float32 in [-1, 1]."""
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if x.ndim != 1:
        raise AudioError(f"audio must be mono or multi-channel frames, not shape {x.shape}")
    if rate != SAMPLE_RATE:
        ratio = Fraction(SAMPLE_RATE, int(rate)).limit_denominator(1000)
        x = resample_poly(x, ratio.numerator, ratio.denominator)
    return np.clip(x, -1.0, 1.0).astype(np.float32)


def _ffmpeg_decode(path: Path) -> np.ndarray:
    import imageio_ffmpeg

    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(path), "-vn", "-ac", "1",
           "-ar", str(SAMPLE_RATE), "-f", "f32le", "-"]
    res = subprocess.run(cmd, capture_output=True, timeout=600)
    if res.returncode != 0:
        reason = res.stderr.decode(errors="replace").strip().splitlines()
        raise AudioError(f"{path}: cannot decode audio ({reason[-1] if reason else 'ffmpeg failed'}); "
                         "give a wav, flac, mp3, ogg, m4a or mov file with a sound track")
    return np.frombuffer(res.stdout, dtype="<f4").copy()


def load_audio(path: str | Path) -> np.ndarray:
    """The file's sound as 16 kHz mono float32; a one-line AudioError when it cannot be used."""
    p = Path(path)
    if not p.is_file():
        raise AudioError(f"{p}: audio file not found")
    try:
        data, rate = sf.read(str(p), dtype="float32", always_2d=True)
        audio = to_mono_16k(data, rate)
    except (sf.LibsndfileError, RuntimeError, TypeError):
        log.debug("%s: soundfile cannot read it, trying ffmpeg", p)
        audio = _ffmpeg_decode(p)
    if audio.size == 0:
        raise AudioError(f"{p}: the file has no audio samples")
    if not np.all(np.isfinite(audio)):
        raise AudioError(f"{p}: the audio contains NaN or infinite samples; re-export it")
    return audio

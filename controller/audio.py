"""Audio in: any file a user has, as 16 kHz mono float32 — whole, or block by block.

soundfile reads wav, flac, ogg and mp3 directly; anything else (m4a, mov, mp4, …) is decoded by
the ffmpeg binary that imageio-ffmpeg ships. Stereo is mixed down and other rates resampled
with a polyphase filter, so every part of the pipeline can assume one format. `iter_audio` reads
a file of any length in constant memory; its blocks, joined, are exactly `load_audio`'s samples
(the resampler carries its filter's context across blocks), and `load_audio` is made of them.
"""

from __future__ import annotations

import logging
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import soundfile as sf

from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)
# Resampling imports what it needs (fractions, scipy.signal) where it runs: a 16 kHz file needs
# neither, and they cost start-up (scipy.signal far more than `infer` may take in all).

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
        from fractions import Fraction

        from scipy.signal import resample_poly

        ratio = Fraction(SAMPLE_RATE, int(rate)).limit_denominator(1000)
        x = resample_poly(x, ratio.numerator, ratio.denominator)
    return np.clip(x, -1.0, 1.0).astype(np.float32)


class Resampler:
    """`resample_poly` to 16 kHz, block by block: each output sample is computed with all the input
    it depends on, so the blocks joined equal the whole signal resampled at once."""

    def __init__(self, rate: int) -> None:
        from fractions import Fraction

        ratio = Fraction(SAMPLE_RATE, int(rate)).limit_denominator(1000)
        self.up, self.down = ratio.numerator, ratio.denominator
        # the filter reaches 10·max(up, down) upsampled samples each way: that many inputs / up, and a
        # block must start on a multiple of `down` for its outputs to fall on the whole signal's grid
        reach = 10 * max(self.up, self.down) // self.up + 2
        self.context = -(-reach // self.down) * self.down
        self.buf = np.zeros(0, np.float64)
        self.buf_start = 0  # absolute input index of buf[0], a multiple of `down`
        self.seen = 0  # input samples fed
        self.done = 0  # output samples given out

    def _run(self, upto: int) -> np.ndarray:
        """Whole-signal output samples [done, upto) from the buffer."""
        from scipy.signal import resample_poly

        if upto <= self.done:
            return np.zeros(0, np.float64)
        y = resample_poly(self.buf, self.up, self.down)
        first = self.buf_start * self.up // self.down
        out = y[self.done - first:upto - first]
        self.done = upto
        keep_from = max(0, (self.done * self.down // self.up - self.context) // self.down * self.down)
        if keep_from > self.buf_start:
            self.buf = self.buf[keep_from - self.buf_start:]
            self.buf_start = keep_from
        return out

    def feed(self, x: np.ndarray) -> np.ndarray:
        self.buf = np.concatenate([self.buf, x])
        self.seen += x.size
        safe = max(0, (self.seen - self.context) * self.up // self.down)
        return self._run(safe)

    def flush(self) -> np.ndarray:
        total = -(-self.seen * self.up // self.down)  # resample_poly's output length: ceil(n·up/down)
        return self._run(total)


BLOCK_S = 30.0
"""Seconds of audio per block when a file is read block by block."""


def _sf_blocks(path: Path, block_s: float) -> Iterator[np.ndarray]:
    """soundfile's blocks as 16 kHz mono float32; RuntimeError etc. when soundfile cannot read it."""
    with sf.SoundFile(str(path)) as f:
        rate = f.samplerate
        if not f.seekable():  # a header-less stream (raw GSM, …): soundfile reads it only whole
            data, _ = sf.read(str(path), dtype="float32", always_2d=True)
            if data.size:
                yield to_mono_16k(data, rate)
            return
        resampler = Resampler(rate) if rate != SAMPLE_RATE else None
        for block in f.blocks(blocksize=max(1, int(block_s * rate)), dtype="float32", always_2d=True):
            x = block.astype(np.float64).mean(axis=1)
            y = resampler.feed(x) if resampler is not None else x
            if y.size:
                yield np.clip(y, -1.0, 1.0).astype(np.float32)
        if resampler is not None:
            tail = resampler.flush()
            if tail.size:
                yield np.clip(tail, -1.0, 1.0).astype(np.float32)


def _ffmpeg_blocks(path: Path, block_s: float) -> Iterator[np.ndarray]:
    """ffmpeg's decode, already 16 kHz mono, read from its pipe block by block."""
    import imageio_ffmpeg

    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(path), "-vn", "-ac", "1",
           "-ar", str(SAMPLE_RATE), "-f", "f32le", "-"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    size = 4 * max(1, int(block_s * SAMPLE_RATE))
    try:
        while chunk := proc.stdout.read(size):
            usable = len(chunk) // 4 * 4
            yield np.frombuffer(chunk[:usable], dtype="<f4").copy()
        err = proc.stderr.read()
        if proc.wait() != 0:
            reason = err.decode(errors="replace").strip().splitlines()
            raise AudioError(f"{path}: cannot decode audio ({reason[-1] if reason else 'ffmpeg failed'}); "
                             "give a wav, flac, mp3, ogg, m4a or mov file with a sound track")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _readable_by_soundfile(path: Path) -> bool:
    try:
        sf.info(str(path))
    except (sf.LibsndfileError, RuntimeError, TypeError):
        return False
    return True


def iter_audio(path: str | Path, block_s: float = BLOCK_S) -> Iterator[np.ndarray]:
    """The file's sound as 16 kHz mono float32 blocks (about `block_s` seconds each), in constant
    memory; a one-line AudioError when it cannot be used."""
    p = Path(path)
    if not p.is_file():
        raise AudioError(f"{p}: audio file not found")
    blocks = _sf_blocks(p, block_s) if _readable_by_soundfile(p) else _ffmpeg_blocks(p, block_s)
    total = 0
    try:
        for block in blocks:
            if not np.all(np.isfinite(block)):
                raise AudioError(f"{p}: the audio contains NaN or infinite samples; re-export it")
            total += block.size
            yield block
    except (sf.LibsndfileError, RuntimeError) as err:
        raise AudioError(f"{p}: cannot read audio ({err}); give a wav, flac, mp3, ogg, m4a or mov file") from None
    if total == 0:
        raise AudioError(f"{p}: the file has no audio samples")


def load_audio(path: str | Path) -> np.ndarray:
    """The file's whole sound as 16 kHz mono float32 (`iter_audio`'s blocks joined)."""
    return np.concatenate(list(iter_audio(path)))

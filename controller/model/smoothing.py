"""Smoothing of predicted tracks: Savitzky–Golay offline (the speaker-agnostic paper), One Euro live.

Savitzky–Golay fits a low-order polynomial around each frame, so it removes frame-to-frame
jitter while keeping the depth of short events such as a 60 ms lip closure better than a moving
average; it needs future frames, so it is for whole utterances. A lip closure is the one event
it must not soften, so `smooth_offline` smooths the jaw under the lips but keeps, frame by
frame, the share of the jaw's opening that the lips cancel (mouthClose / jawOpen). For
streaming, the One Euro filter (Casiez et al., CHI 2012) is causal and adapts its cut-off to the
speed of the motion: strong smoothing when the face is still, little lag when it moves fast.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
from animaface.controller.arkit import ARKIT_INDEX

SAVGOL_WINDOW = 9  # frames at 100 fps: 90 ms (chosen on validation voices over 5, 7, 9)
SAVGOL_ORDER = 2
JAW_SHUT = 0.01  # jawOpen below this parts the lips by well under a millimetre
_JAW, _CLOSE = ARKIT_INDEX["jawOpen"], ARKIT_INDEX["mouthClose"]


def savgol_filter(v: np.ndarray, window: int, order: int) -> np.ndarray:
    """scipy.signal.savgol_filter(v, window, order, axis=0, mode="interp"), in numpy: importing
    scipy.signal alone takes longer than `animaface infer` may take in all (docs/benchmarks.md),
    and this is the only thing infer wanted from it (tested equal to scipy's within 1e-6).

    Each frame becomes the value at its centre of the least-squares polynomial of `order` through
    the `window` frames around it; the first and last half-windows are read off the polynomial
    fitted to the first and last whole window."""
    half = window // 2
    design = np.vander(np.arange(-half, half + 1, dtype=np.float64), order + 1, increasing=True)
    fit = np.linalg.pinv(design)  # (order + 1, window): window samples → polynomial coefficients
    x = np.asarray(v, np.float64)
    out = np.empty_like(x)
    windows = np.lib.stride_tricks.sliding_window_view(x, window, axis=0)  # (T - window + 1, C, window)
    out[half:x.shape[0] - half] = windows @ fit[0]
    out[:half] = design[:half] @ (fit @ x[:window])
    out[x.shape[0] - half:] = design[half + 1:] @ (fit @ x[-window:])
    return out


def savgol(values: np.ndarray, window: int = SAVGOL_WINDOW, order: int = SAVGOL_ORDER) -> np.ndarray:
    """(T, C) → the same, smoothed along time and clipped to [0, 1]; short inputs pass through."""
    v = np.asarray(values, np.float32)
    w = min(window, v.shape[0] if v.shape[0] % 2 else v.shape[0] - 1)
    if w <= order:
        return v.copy()
    return np.clip(savgol_filter(v, w, order), 0.0, 1.0).astype(np.float32)


def smooth_offline(values: np.ndarray, window: int = SAVGOL_WINDOW) -> np.ndarray:
    """(T, 52) ARKit weights → Savitzky–Golay smoothed, mouthClose following the smoothed jaw at
    the unsmoothed closure share, so a lip closure a few frames long stays shut. (Where the jaw is
    nearly shut the share means nothing and the lips are shut anyway: mouthClose is smoothed there.)"""
    v = np.asarray(values, np.float32)
    out = savgol(v, window)
    jaw = v[:, _JAW]
    share = np.clip(v[:, _CLOSE] / np.maximum(jaw, 1e-6), 0.0, 1.0)
    out[:, _CLOSE] = np.where(jaw > JAW_SHUT, share * out[:, _JAW], out[:, _CLOSE])
    return out


def smooth_blocks(blocks: Iterable[np.ndarray], window: int = SAVGOL_WINDOW) -> Iterator[np.ndarray]:
    """`smooth_offline` of frames that arrive block by block: each frame is smoothed once the frames
    it depends on are in (half a window either side, a whole window at the ends), so the blocks
    joined equal the whole track smoothed at once, in constant memory."""
    half, keep = window // 2, 2 * window
    buf: np.ndarray | None = None
    buf_start = done = 0  # absolute index of buf[0]; frames given out

    def smoothed(upto: int) -> np.ndarray:
        nonlocal buf, buf_start, done
        assert buf is not None
        end = buf_start + buf.shape[0]
        start = max(buf_start, min(done - half, end - keep))
        out = smooth_offline(buf[start - buf_start:], window)[done - start:upto - start]
        done = upto
        drop = max(0, done - keep - buf_start)
        buf, buf_start = buf[drop:], buf_start + drop
        return out

    for block in blocks:
        f = np.asarray(block, np.float32)
        buf = f.copy() if buf is None else np.concatenate([buf, f])
        end = buf_start + buf.shape[0]
        if end >= keep and end - half > done:
            yield smoothed(end - half)
    if buf is not None and buf_start + buf.shape[0] > done:
        yield smoothed(buf_start + buf.shape[0])


class OneEuro:
    """Causal adaptive low-pass per channel; call it once per frame."""

    def __init__(self, channels: int, fps: float, min_cutoff_hz: float = 10.0, beta: float = 5.0,
                 d_cutoff_hz: float = 1.0) -> None:
        self.dt = 1.0 / fps
        self.min_cutoff, self.beta, self.d_cutoff = min_cutoff_hz, beta, d_cutoff_hz
        self._x = np.zeros(channels)
        self._dx = np.zeros(channels)
        self._primed = False

    def _alpha(self, cutoff: np.ndarray | float) -> np.ndarray:
        tau = 1.0 / (2 * np.pi * np.asarray(cutoff))
        return 1.0 / (1.0 + tau / self.dt)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if not self._primed:
            self._x, self._primed = x.copy(), True
            return x.astype(np.float32)
        dx = (x - self._x) / self.dt
        self._dx += self._alpha(self.d_cutoff) * (dx - self._dx)
        a = self._alpha(self.min_cutoff + self.beta * np.abs(self._dx))
        self._x = self._x + a * (x - self._x)
        return np.clip(self._x, 0.0, 1.0).astype(np.float32)

    def run(self, values: np.ndarray) -> np.ndarray:
        """Filter a whole (T, C) array frame by frame (as streaming would)."""
        return np.stack([self(v) for v in np.asarray(values)]) if len(values) else np.asarray(values, np.float32)

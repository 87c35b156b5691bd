"""The blendshape track: named ARKit channels over time, float32 in [0, 1].

It is the seam between the speech model (or a file) and retargeting. Times are seconds from
the track's start; a track is either uniformly sampled (fps) or carries explicit times.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES, canonical_name
from animaface.controller.errors import TrackError


MAX_FPS = 1000.0
"""Frame rates beyond this are a typo (a Live Link take is 60 fps, the model's track 100)."""


def check_fps(fps: float, what: str = "fps") -> float:
    """`fps` if it is a frame rate a track can have; a one-line error otherwise."""
    if not (0.0 < fps <= MAX_FPS):  # NaN fails too
        raise TrackError(f"{what} {fps:g}: give a frame rate above 0 and at most {MAX_FPS:g} (e.g. 30, 60 or 100)")
    return fps


@dataclass(frozen=True, eq=False)
class Track:
    """Values[frame, channel] at times[frame]; channel names are canonical ARKit names."""

    times: np.ndarray  # float64, shape (T,), strictly increasing, seconds
    names: tuple[str, ...]
    values: np.ndarray  # float32, shape (T, C), in [0, 1]

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=np.float64)
        values = np.asarray(self.values, dtype=np.float32)
        names = tuple(self.names)
        if times.ndim != 1 or times.size == 0:
            raise TrackError("a track needs at least one frame (times is empty)")
        if values.shape != (times.size, len(names)):
            raise TrackError(f"track values have shape {values.shape}, expected {(times.size, len(names))}")
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise TrackError("track times must be finite and strictly increasing")
        canon = [canonical_name(n) for n in names]
        bad = [n for n, c in zip(names, canon) if c is None]
        if bad:
            raise TrackError(f"unknown blendshape names: {', '.join(bad)}")
        if len(set(canon)) != len(canon):
            raise TrackError("a blendshape channel appears twice in the track")
        if not np.all(np.isfinite(values)) or values.min(initial=0) < 0 or values.max(initial=0) > 1:
            raise TrackError("track values must be finite and within [0, 1]")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "names", tuple(c for c in canon if c is not None))

    @classmethod
    def from_fps(cls, fps: float, names: Sequence[str], values: np.ndarray, start: float = 0.0) -> "Track":
        """A uniformly sampled track: frame k at start + k / fps."""
        check_fps(fps)
        n = np.asarray(values).shape[0]
        return cls(start + np.arange(n, dtype=np.float64) / fps, tuple(names), values)

    @classmethod
    def zeros(cls, fps: float, duration_s: float, names: Sequence[str] = ARKIT_NAMES) -> "Track":
        """A neutral face for `duration_s` seconds."""
        n = max(1, int(round(duration_s * fps)) + 1)
        return cls.from_fps(fps, names, np.zeros((n, len(names)), np.float32))

    @property
    def n_frames(self) -> int:
        return int(self.times.size)

    @property
    def duration_s(self) -> float:
        return float(self.times[-1] - self.times[0])

    @property
    def fps(self) -> float | None:
        """The frame rate when frames are uniformly spaced (within 1 %), else None."""
        if self.n_frames < 2:
            return None
        dt = np.diff(self.times)
        mean = float(dt.mean())
        return 1.0 / mean if np.all(np.abs(dt - mean) <= 0.01 * mean) else None

    def channel(self, name: str) -> np.ndarray:
        """One channel's values over time; zeros when the track lacks it (a neutral channel)."""
        canon = canonical_name(name)
        if canon is None:
            raise TrackError(f"unknown blendshape name {name!r}")
        if canon in self.names:
            return self.values[:, self.names.index(canon)]
        return np.zeros(self.n_frames, np.float32)

    def sample(self, t: np.ndarray | float) -> np.ndarray:
        """Values at times `t` (seconds), linearly interpolated, held at the ends: shape (len(t), C)."""
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.empty((tt.size, len(self.names)), np.float32)
        for c in range(len(self.names)):
            out[:, c] = np.interp(tt, self.times, self.values[:, c])
        return out

    def resample(self, fps: float) -> "Track":
        """The same motion at another frame rate, from the first frame to the last.

        Linear interpolation: going down in rate (60 → 30 fps) first averages neighbouring
        frames with a box filter of the new frame's width, so fast motion does not alias.
        """
        return concat_tracks(list(iter_resample([self], fps)))

    def to_arkit52(self) -> "Track":
        """The same track with all 52 ARKit channels in canonical order (missing ones neutral)."""
        values = np.zeros((self.n_frames, len(ARKIT_NAMES)), np.float32)
        for c, name in enumerate(self.names):
            values[:, ARKIT_INDEX[name]] = self.values[:, c]
        return Track(self.times, ARKIT_NAMES, values)

    def shifted(self, offset_s: float) -> "Track":
        """The same track starting `offset_s` later (negative: earlier)."""
        return Track(self.times + offset_s, self.names, self.values)


def concat_tracks(parts: Sequence[Track]) -> Track:
    """One track from consecutive parts (the same channels, times going on)."""
    if len(parts) == 1:
        return parts[0]
    return Track(np.concatenate([p.times for p in parts]), parts[0].names, np.concatenate([p.values for p in parts]))


def _box_sampled(times: np.ndarray, values: np.ndarray, width: int, at: np.ndarray) -> np.ndarray:
    """`values` box-filtered over `width` frames (edges held), then sampled at times `at`."""
    if width > 1:
        kernel = np.ones(width, np.float32) / width
        padded = np.pad(values, ((width // 2, width - 1 - width // 2), (0, 0)), mode="edge")
        values = np.stack([np.convolve(padded[:, c], kernel, mode="valid") for c in range(values.shape[1])], axis=1)
    values = np.clip(values, 0.0, 1.0)
    out = np.empty((at.size, values.shape[1]), np.float32)
    for c in range(values.shape[1]):
        out[:, c] = np.interp(at, times, values[:, c])
    return out


def iter_resample(chunks: Iterable[Track], fps: float) -> Iterator[Track]:
    """`Track.resample` of a track given as consecutive chunks, chunk by chunk, in constant memory.

    Whether to box-filter (going down by more than 1.5×) is decided on the first chunk's frame
    rate. Each output frame is computed from a window of source frames that holds every frame it
    depends on, so the parts joined equal the whole track resampled at once."""
    check_fps(fps, "--fps")
    it = iter(chunks)
    first = next(it, None)
    if first is None:
        return
    times, values, names = first.times, first.values, first.names
    while times.size < 2 and (more := next(it, None)) is not None:  # a rate needs two frames
        times, values = np.concatenate([times, more.times]), np.concatenate([values, more.values])
    src_fps = Track(times, names, values).fps
    width = int(round(src_fps / fps)) if src_fps is not None and src_fps > fps * 1.5 else 1
    reach = width + 2  # source frames an output frame's box and interpolation reach either side
    t0 = float(times[0])
    k = 0  # next output frame: time t0 + k / fps

    def part(upto: int) -> Track | None:
        nonlocal k
        if upto <= k:
            return None
        at = t0 + np.arange(k, upto) / fps
        out = Track(at, names, _box_sampled(times, values, width, at))
        k = upto
        return out

    for chunk in it:
        times, values = np.concatenate([times, chunk.times]), np.concatenate([values, chunk.values])
        if times.size > 2 * reach:
            safe = times[-reach - 1]  # later outputs may still depend on frames to come
            if (p := part(int(np.floor((safe - t0) * fps + 1e-9)) + 1)) is not None:
                yield p
            cut = max(0, int(np.searchsorted(times, t0 + k / fps, side="right")) - 1 - reach)
            times, values = times[cut:], values[cut:]  # what the next outputs still reach
    n = int(np.floor((times[-1] - t0) * fps + 1e-9)) + 1
    if (p := part(n)) is not None:
        yield p

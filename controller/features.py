"""The audio front end: log-mel frames at 100 fps with a causal running normalisation.

One definition serves training and the runtime: training precomputes features with these very
functions, the runtime calls them hop by hop. Framing is causal — frame k is computed from the
400 samples that end at sample (k + 1)·160 — so offline and streaming give identical frames.
Streaming computes them inside the ONNX step graphs (one onnxruntime call per hop or block of
hops, no numpy on the live path): controller/model/train/frontend.py is their half, tested
against this file.

Normalisation subtracts a running mean per band (an exponential average over ~1.5 s of
speech, updated only on frames loud enough to be speech) and divides by a fixed scale. In the
log domain that removes gain and microphone colouring, which a robot's microphone adds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from animaface.controller.audio import SAMPLE_RATE


@dataclass(frozen=True)
class FeatureConfig:
    """Everything that defines a feature frame; stored with every trained model."""

    sample_rate: int = SAMPLE_RATE
    hop: int = 160  # 10 ms → 100 frames/s, the model's frame rate
    window: int = 400  # 25 ms Hann window
    n_fft: int = 512
    n_mels: int = 80
    fmin_hz: float = 40.0
    fmax_hz: float = 7600.0
    log_floor: float = 1e-5
    norm_time_s: float = 1.5  # running-mean time constant
    speech_gate_db: float = 35.0  # frames this far below the loudest recent frame do not update the mean
    init_mean: tuple[float, ...] = field(default_factory=tuple)  # per band; empty → 0 everywhere
    scale: float = 3.0

    @property
    def fps(self) -> float:
        return self.sample_rate / self.hop

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> "FeatureConfig":
        d = dict(d)
        d["init_mean"] = tuple(d.get("init_mean", ()))  # type: ignore[arg-type]
        return cls(**d)  # type: ignore[arg-type]


def _hz_to_mel(f: np.ndarray) -> np.ndarray:
    return 2595.0 * np.log10(1.0 + f / 700.0)


def _mel_to_hz(m: np.ndarray) -> np.ndarray:
    return 700.0 * (10.0 ** (m / 2595.0) - 1.0)


def _mel_edges_hz(cfg: FeatureConfig) -> np.ndarray:
    """The n_mels + 2 band edges (Hz), equally spaced on the HTK mel scale."""
    return _mel_to_hz(np.linspace(_hz_to_mel(np.array(cfg.fmin_hz)), _hz_to_mel(np.array(cfg.fmax_hz)), cfg.n_mels + 2))


def mel_centres_hz(cfg: FeatureConfig) -> np.ndarray:
    """(n_mels,) centre frequency of each mel band, Hz."""
    return _mel_edges_hz(cfg)[1:-1]


def mel_filterbank(cfg: FeatureConfig) -> np.ndarray:
    """(n_mels, n_fft//2 + 1) triangular filters on the HTK mel scale, peak 1 (HTK style).

    Peak-normalised rather than area-normalised, so band energies of ordinary speech sit far
    above `log_floor` and the floor only matters for true digital silence.
    """
    freqs = np.linspace(0.0, cfg.sample_rate / 2, cfg.n_fft // 2 + 1)
    edges = _mel_edges_hz(cfg)
    fb = np.zeros((cfg.n_mels, freqs.size))
    for m in range(cfg.n_mels):
        lo, mid, hi = edges[m], edges[m + 1], edges[m + 2]
        rising = (freqs - lo) / (mid - lo)
        falling = (hi - freqs) / (hi - mid)
        fb[m] = np.clip(np.minimum(rising, falling), 0.0, None)
    return fb


class LogMel:
    """Raw log-mel frames (before normalisation) from windows of `cfg.window` samples."""

    def __init__(self, cfg: FeatureConfig) -> None:
        self.cfg = cfg
        self.fb = mel_filterbank(cfg).astype(np.float32)
        self.fbT = np.ascontiguousarray(self.fb.T)
        self.win = np.hanning(cfg.window + 2)[1:-1].astype(np.float32)

    def frames(self, windows: np.ndarray) -> np.ndarray:
        """(N, window) sample windows → (N, n_mels) log-mel."""
        spec = np.fft.rfft(windows * self.win, n=self.cfg.n_fft, axis=-1)
        power = (spec.real * spec.real + spec.imag * spec.imag).astype(np.float32)
        return np.log(power @ self.fbT + self.cfg.log_floor)


class RunningNorm:
    """The causal per-band mean subtraction, gated on loudness. State: mean, recent peak level."""

    def __init__(self, cfg: FeatureConfig) -> None:
        self.cfg = cfg
        init = np.array(cfg.init_mean, np.float32) if cfg.init_mean else np.zeros(cfg.n_mels, np.float32)
        self.mean = init.copy()
        self.alpha = 1.0 - np.exp(-1.0 / (cfg.norm_time_s * cfg.fps))
        self.peak = float(init.mean())
        self.gate = cfg.speech_gate_db / (10.0 / np.log(10.0))  # dB → natural-log power units
        self.peak_decay = 1.0 - np.exp(-1.0 / (5.0 * cfg.fps))  # the peak forgets over ~5 s
        self._inv_scale = np.float32(1.0 / cfg.scale)
        self._step = np.float32(self.alpha * cfg.scale)

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """One raw log-mel frame → normalised frame; then update the state with it."""
        out = (frame - self.mean) * self._inv_scale
        level = float(frame.mean())
        self.peak = max(level, self.peak - self.peak_decay * (self.peak - level))
        if level > self.peak - self.gate:
            self.mean += self._step * out  # α·(frame − mean), from the frame already centred
        return out


def features(audio: np.ndarray, cfg: FeatureConfig | None = None) -> np.ndarray:
    """A whole utterance (16 kHz mono) → (n_frames, n_mels) normalised features, frame k at k·10 ms.

    n_frames = len(audio) // hop: a trailing part-hop is dropped, as streaming would not yet
    have produced it.
    """
    cfg = cfg or FeatureConfig()
    x = np.asarray(audio, np.float32)
    n = x.size // cfg.hop
    padded = np.concatenate([np.zeros(cfg.window - cfg.hop, np.float32), x[: n * cfg.hop]])
    idx = np.arange(cfg.window)[None, :] + cfg.hop * np.arange(n)[:, None]
    raw = LogMel(cfg).frames(padded[idx]) if n else np.zeros((0, cfg.n_mels), np.float32)
    norm = RunningNorm(cfg)
    return np.stack([norm(f) for f in raw]) if n else raw


#: The front end's streaming state, in the step graph's input order: the last window − hop samples,
#: the running mean per band and the recent peak level.
FRONT_END_STATES: tuple[str, ...] = ("samples", "norm_mean", "norm_peak")


def front_end_state(cfg: FeatureConfig) -> dict[str, np.ndarray]:
    """The initial streaming state of the front end (batch 1), as `features()` starts an utterance.

    The streaming step graph computes the features itself (controller/model/train/frontend.py,
    tested against `features()`), so the runtime passes these arrays in and out of it."""
    if cfg.window < cfg.hop:
        raise ValueError(f"window {cfg.window} is shorter than hop {cfg.hop}")
    norm = RunningNorm(cfg)
    arrays = (np.zeros((1, cfg.window - cfg.hop), np.float32), norm.mean[None].astype(np.float32),
              np.full((1, 1), norm.peak, np.float32))
    return dict(zip(FRONT_END_STATES, arrays))

"""Audio in and the log-mel front end: any file to 16 kHz mono, offline frames == streaming frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from animaface.controller.audio import AudioError, load_audio
from animaface.controller.features import FeatureConfig, features, front_end_state, mel_filterbank
from animaface.controller.sample import synthesize_audio


@pytest.fixture(scope="module")
def speechlike() -> np.ndarray:
    return synthesize_audio()


def test_stereo_44k_becomes_mono_16k(tmp_path: Path, speechlike: np.ndarray) -> None:
    from scipy.signal import resample_poly

    x44 = resample_poly(speechlike, 441, 160).astype(np.float32)
    stereo = np.stack([x44, 0.5 * x44], axis=1)
    path = tmp_path / "stereo.flac"
    sf.write(path, stereo, 44100)
    back = load_audio(path)
    assert abs(back.size - speechlike.size) <= 2
    n = min(back.size, speechlike.size)
    corr = np.corrcoef(back[:n], 0.75 * speechlike[:n])[0, 1]
    assert corr > 0.99


def test_mp3_and_m4a_through_ffmpeg(tmp_path: Path, speechlike: np.ndarray) -> None:
    import subprocess

    import imageio_ffmpeg

    wav = tmp_path / "a.wav"
    sf.write(wav, speechlike, 16000)
    for ext in ("mp3", "m4a"):
        out = tmp_path / f"a.{ext}"
        subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-y", "-i", str(wav), str(out)], check=True)
        back = load_audio(out)
        assert abs(back.size - speechlike.size) < 0.1 * 16000  # codecs pad a little


@pytest.mark.parametrize("content,expect", [(None, "audio file not found"), (b"not audio at all", "cannot decode audio")])
def test_unreadable_audio_is_one_line_error(tmp_path: Path, content: bytes | None, expect: str) -> None:
    path = tmp_path / "x.wav"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(AudioError, match=expect) as info:
        load_audio(path)
    assert "\n" not in str(info.value)


def test_empty_audio(tmp_path: Path) -> None:
    path = tmp_path / "empty.wav"
    sf.write(path, np.zeros(0, np.float32), 16000)
    with pytest.raises(AudioError, match="no audio samples"):
        load_audio(path)


def test_filterbank_covers_band() -> None:
    fb = mel_filterbank(FeatureConfig())
    assert fb.shape == (80, 257)
    assert np.all(fb.sum(axis=1) > 0)


def test_frames_are_causal(speechlike: np.ndarray) -> None:
    """Frame k must not change when audio after sample (k+1)·160 changes."""
    a = features(speechlike)
    tampered = speechlike.copy()
    tampered[200 * 160:] = 0.0
    b = features(tampered)
    np.testing.assert_allclose(a[:200], b[:200], atol=1e-6)


def test_running_norm_removes_gain(speechlike: np.ndarray) -> None:
    """20 dB quieter (microphone further away): once the running mean settles, speech frames agree."""
    x = np.tile(speechlike, 3) + np.random.default_rng(0).normal(0, 3e-3, 3 * speechlike.size).astype(np.float32)
    loud, quiet = features(x), features(0.1 * x)
    level = np.sqrt(np.mean(x[: loud.shape[0] * 160].reshape(-1, 160) ** 2, axis=1))
    keep = (level > 0.05) & (np.arange(loud.shape[0]) > loud.shape[0] - 400)
    diff = np.abs(loud[keep] - quiet[keep]).mean()
    assert diff < 0.1 and diff < 0.2 * np.abs(loud[keep]).mean()
    first = np.abs(loud[:20] - quiet[:20]).mean()
    assert first > 3 * diff  # it is the normalisation that removed it


def test_front_end_state_starts_like_an_utterance() -> None:
    st = front_end_state(FeatureConfig())
    assert st["samples"].shape == (1, 240) and not st["samples"].any()
    assert st["norm_mean"].shape == (1, 80) and st["norm_peak"].shape == (1, 1)
    with pytest.raises(ValueError, match="shorter than hop"):
        front_end_state(FeatureConfig(window=100))

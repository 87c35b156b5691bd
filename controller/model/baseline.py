"""The classic animatronics lip-sync: jaw opening follows the loudness of the audio.

This is what hobby "audio servo drivers" do: an envelope follower on the signal, an automatic
level (the loudest recent level opens the jaw fully, `range_db` below it keeps it shut), and
fast-attack / slow-release smoothing. It is causal and needs no model. Only jawOpen moves, so it
cannot close the lips on a voiced /m/ nor round them: the evaluation runs it to show what the
speech model adds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES

FPS = 100.0
HOP = 160


@dataclass(frozen=True)
class BaselineConfig:
    window: int = 320  # 20 ms RMS window ending at each hop
    range_db: float = 30.0  # this far below the running peak the jaw is shut
    gate_db: float = -55.0  # below this level (dBFS) the jaw is shut however quiet the talker is
    peak_decay_db_s: float = 6.0  # the running peak falls this fast in quiet
    max_open: float = 0.8
    attack_s: float = 0.015
    release_s: float = 0.06


def jaw_from_amplitude(audio: np.ndarray, cfg: BaselineConfig = BaselineConfig()) -> np.ndarray:
    """(len // 160,) jawOpen in [0, max_open] from 16 kHz audio, frame k at k·10 ms, causal."""
    x = np.asarray(audio, np.float64)
    n = x.size // HOP
    padded = np.concatenate([np.zeros(cfg.window - HOP), x[: n * HOP]])
    idx = np.arange(cfg.window)[None, :] + HOP * np.arange(n)[:, None]
    db = 20 * np.log10(np.sqrt(np.mean(padded[idx] ** 2, axis=1)) + 1e-6) if n else np.zeros(0)
    jaw = np.zeros(n)
    floor_peak = cfg.gate_db + cfg.range_db  # the automatic level never opens the jaw on noise
    peak, state = floor_peak, 0.0
    decay = cfg.peak_decay_db_s / FPS
    a_att = 1 - np.exp(-1 / (cfg.attack_s * FPS))
    a_rel = 1 - np.exp(-1 / (cfg.release_s * FPS))
    for k in range(n):
        peak = max(db[k], peak - decay, floor_peak)
        target = np.clip((db[k] - (peak - cfg.range_db)) / cfg.range_db, 0.0, 1.0) * cfg.max_open
        state += (a_att if target > state else a_rel) * (target - state)
        jaw[k] = state
    return jaw


def baseline_frames(audio: np.ndarray, cfg: BaselineConfig = BaselineConfig()) -> np.ndarray:
    """(len // 160, 52) weights: jawOpen from loudness, every other channel neutral."""
    jaw = jaw_from_amplitude(audio, cfg)
    out = np.zeros((jaw.size, len(ARKIT_NAMES)), np.float32)
    out[:, ARKIT_INDEX["jawOpen"]] = jaw
    return out

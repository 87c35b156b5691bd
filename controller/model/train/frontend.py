"""The audio front end as torch ops, for the streaming step graph: one hop of samples → one frame.

The same computation as controller/features.py (the definition, in numpy, which training
uses), written so that it exports to a handful of ONNX nodes: the windowed DFT is one matrix
product, the power spectrum and the mel filterbank a square and a second product, the running
normalisation a few element-wise ops. Putting it inside the step graph leaves the live path
one onnxruntime call per hop instead of a dozen numpy calls plus one (tests: equal to
`features()` within 1e-4).
"""

from __future__ import annotations

import numpy as np
import torch
from animaface.controller.features import FeatureConfig, LogMel, RunningNorm
from torch import nn


class FrontEndStep(nn.Module):
    """(hop (1, hop), samples, norm_mean, norm_peak) → (frame (1, n_mels), new samples, mean, peak)."""

    def __init__(self, cfg: FeatureConfig) -> None:
        super().__init__()
        mel, norm = LogMel(cfg), RunningNorm(cfg)
        n, k = np.arange(cfg.window)[:, None], np.arange(cfg.n_fft // 2 + 1)[None, :]
        angle = 2.0 * np.pi * n * k / cfg.n_fft
        dft = np.concatenate([np.cos(angle), -np.sin(angle)], axis=1) * mel.win[:, None].astype(np.float64)
        self.register_buffer("dft", torch.tensor(dft, dtype=torch.float32))  # (window, 2·bins): re | im
        fb = np.concatenate([mel.fbT, mel.fbT], axis=0)  # re² and im² both go through the filterbank
        self.register_buffer("fb", torch.tensor(fb, dtype=torch.float32))
        self.hop, self.floor = cfg.hop, float(cfg.log_floor)
        self.inv_scale, self.step = 1.0 / cfg.scale, float(norm.alpha) * cfg.scale
        self.gate, self.peak_decay = float(norm.gate), float(norm.peak_decay)

    def forward(self, hop: torch.Tensor, samples: torch.Tensor, mean: torch.Tensor, peak: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        window = torch.cat([samples, hop], dim=1)
        spec = window @ self.dft
        logmel = torch.log((spec * spec) @ self.fb + self.floor)
        out = (logmel - mean) * self.inv_scale
        level = logmel.mean(dim=1, keepdim=True)
        peak = torch.maximum(level, peak - self.peak_decay * (peak - level))
        speech = (level > peak - self.gate).to(out.dtype)
        return out, window[:, self.hop:], mean + self.step * out * speech, peak

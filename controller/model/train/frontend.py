"""The audio front end as torch ops, for the streaming step graph: one hop of samples → one frame.

The same computation as controller/features.py (the definition, in numpy, which training
uses), written so that it exports to a handful of ONNX nodes and little arithmetic. The
windowed DFT is split Cooley–Tukey style into two small matrix products (`SplitDFT`: about a
third of the multiplications and a thirtieth of the constants of one DFT matrix, the largest
cost of a hop before), the power spectrum and mel filterbank are a square and one product, the
running normalisation a few element-wise ops. Putting it inside the step graph leaves the live
path one onnxruntime call per hop (tests: equal to `features()` within 1e-4).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from animaface.controller.features import FeatureConfig, LogMel, RunningNorm
from torch import nn


class SplitDFT(nn.Module):
    """Power-spectrum-ready DFT of windows (B, window) zero-padded to n_fft, as two small products.

    With n_fft = N1·N2, sample n = n1 + N1·n2 and bin k = k2 + N2·k1:
    X[k] = Σ_n1 e^(−2πi·n1·k1/N1) · t[n1, k2] · A[n1, k2], A[n1, k2] = Σ_n2 x[n1 + N1·n2] e^(−2πi·n2·k2/N2),
    twiddles t[n1, k2] = e^(−2πi·n1·k2/n_fft). Stage 1 is one product shared by all n1, the
    twiddles one element-wise multiply-add (stage 1 also yields A with real and imaginary parts
    swapped, for the cross terms), stage 2 one product shared by all k2 — each a single node
    of small matrices. N1 = gcd(n_fft, window), so the window needs no padding. Output:
    (B, N2·2·K1) real and imaginary parts of the bins k = k2 + N2·k1, k1 < K1 — `fold_filterbank`
    orders a filterbank to match (bins past n_fft/2 get no weight).
    """

    def __init__(self, window: np.ndarray, n_fft: int) -> None:
        super().__init__()
        w = window.size
        n1 = math.gcd(n_fft, w)
        n2, rows = n_fft // n1, w // n1
        k1s = n_fft // (2 * n2) + 1  # enough k1 to reach bin n_fft/2
        self.n1, self.n2, self.rows, self.k1s, self.n_fft = n1, n2, rows, k1s, n_fft
        self.register_buffer("win", torch.tensor(window, dtype=torch.float32)[None])
        a = 2.0 * np.pi * np.arange(n2)[:, None] * np.arange(rows)[None, :] / n2  # (k2, n2)
        cos, sin = np.cos(a), -np.sin(a)  # e^(−iθ) = cos + i·sin
        plain = np.stack([cos, sin], axis=1).reshape(2 * n2, rows)  # rows: k2 re, k2 im, …
        swapped = np.stack([sin, cos], axis=1).reshape(2 * n2, rows)  # k2 im, k2 re, …
        self.register_buffer("stage1", torch.tensor(np.concatenate([plain, swapped]), dtype=torch.float32))
        th = 2.0 * np.pi * np.arange(n2)[:, None] * np.arange(n1)[None, :] / n_fft  # (k2, n1)
        c, s = np.cos(th), np.sin(th)  # A·t: re = A_re·c + A_im·s, im = A_im·c − A_re·s
        tw = np.stack([np.stack([c, c], 1).reshape(2 * n2, n1), np.stack([s, -s], 1).reshape(2 * n2, n1)])
        self.register_buffer("twiddle", torch.tensor(tw, dtype=torch.float32))  # (2, 2·N2, N1)
        ph = 2.0 * np.pi * np.arange(n1)[:, None] * np.arange(k1s)[None, :] / n1  # (n1, k1)
        u, v = np.cos(ph), -np.sin(ph)
        stage2 = np.block([[u, v], [-v, u]])  # (2·N1: re | im of B, 2·K1: re | im of X)
        self.register_buffer("stage2", torch.tensor(stage2, dtype=torch.float32))
        k = np.arange(n2)[:, None] + n2 * np.arange(k1s)[None, :]  # (k2, k1) bin numbers
        self.bins = np.repeat(k[:, None, :], 2, axis=1).reshape(-1)  # bin of each output column

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        a = self.stage1 @ (x * self.win).reshape(b, self.rows, self.n1)  # (B, 4·N2, N1): A, A swapped
        t = (a.reshape(b, 2, 2 * self.n2, self.n1) * self.twiddle).sum(dim=1)  # (B, 2·N2, N1) twiddled
        return (t.reshape(b, self.n2, 2 * self.n1) @ self.stage2).reshape(b, -1)  # (B, N2·2·K1)

    def fold_filterbank(self, fbT: np.ndarray) -> np.ndarray:
        """(n_fft/2 + 1, n_mels) filterbank → (outputs, n_mels) rows for this DFT's squared outputs."""
        keep = self.bins <= self.n_fft // 2
        out = np.zeros((self.bins.size, fbT.shape[1]), fbT.dtype)
        out[keep] = fbT[self.bins[keep]]
        return out


class FrontEndStep(nn.Module):
    """(hops (1, T·hop), samples, norm_mean, norm_peak) → (T frames side by side (1, T·n_mels),
    new samples, mean, peak). T = `block` hops per call; the running normalisation still
    advances frame by frame, so the frames are those of `features()` whatever T is."""

    def __init__(self, cfg: FeatureConfig, block: int = 1) -> None:
        super().__init__()
        mel, norm = LogMel(cfg), RunningNorm(cfg)
        self.dft = SplitDFT(mel.win.astype(np.float64), cfg.n_fft)
        self.register_buffer("fb", torch.tensor(self.dft.fold_filterbank(mel.fbT), dtype=torch.float32))
        # window j of a block starts j hops in: (T, window) sample indices
        self.register_buffer("frames", torch.arange(block)[:, None] * cfg.hop + torch.arange(cfg.window)[None, :])
        self.block, self.hop, self.floor = block, cfg.hop, float(cfg.log_floor)
        self.inv_scale, self.step = 1.0 / cfg.scale, float(norm.alpha) * cfg.scale
        self.gate, self.peak_decay = float(norm.gate), float(norm.peak_decay)

    def forward(self, hops: torch.Tensor, samples: torch.Tensor, mean: torch.Tensor, peak: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = torch.cat([samples, hops], dim=1)
        windows = x if self.block == 1 else x[0, self.frames]
        spec = self.dft(windows)
        logmel = torch.log((spec * spec) @ self.fb + self.floor)  # (T, n_mels)
        levels = logmel.mean(dim=1, keepdim=True)
        outs = []
        one = self.block == 1  # a single frame needs no slicing
        for j in range(self.block):
            out = ((logmel if one else logmel[j:j + 1]) - mean) * self.inv_scale
            level = levels if one else levels[j:j + 1]
            peak = torch.maximum(level, peak - self.peak_decay * (peak - level))
            mean = mean + torch.where(level > peak - self.gate, self.step * out, 0.0)  # adapts on speech only
            outs.append(out)
        frames = outs[0] if one else torch.cat(outs, dim=1)
        return frames, x[:, self.block * self.hop:], mean, peak

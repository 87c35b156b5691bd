"""Vocal-tract length perturbation (VTLP) of log-mel crops, drawn afresh for every batch.

The held-out voices differ from the training voices mostly in their spectral envelope: a
longer or shorter vocal tract moves every formant by about the same factor. Warping each
crop's frequency axis by a random factor α (Jaitly & Hinton 2013: the band at f takes the
value the original had at f/α) makes every training voice stand in for a family of voices,
at the cost of one gather per batch. It works on the (normalised) features the net reads, so
the corpus and the runtime front end are untouched.
"""

from __future__ import annotations

import numpy as np
import torch
from animaface.controller.features import FeatureConfig, mel_centres_hz


class MelWarp:
    """Warps (B, T, n_mels) features by a factor α ∈ [1 − width, 1 + width] drawn per example."""

    def __init__(self, cfg: FeatureConfig, width: float, rng: np.random.Generator) -> None:
        self.centres = mel_centres_hz(cfg)
        self.bins = np.arange(self.centres.size, dtype=np.float64)
        self.width = width
        self.rng = rng

    def source_bins(self, alpha: float) -> np.ndarray:
        """Fractional bin each band reads from under warp α (edges repeat beyond the range)."""
        return np.interp(self.centres / alpha, self.centres, self.bins)

    def __call__(self, feats: torch.Tensor) -> torch.Tensor:
        if self.width <= 0:
            return feats
        alphas = self.rng.uniform(1.0 - self.width, 1.0 + self.width, feats.shape[0])
        src = torch.from_numpy(np.stack([self.source_bins(a) for a in alphas])).to(feats.dtype)  # (B, n_mels)
        lo = src.floor().long().clamp(max=feats.shape[2] - 1)
        hi = (lo + 1).clamp(max=feats.shape[2] - 1)
        frac = (src - lo.to(src.dtype))[:, None, :]
        idx_lo = lo[:, None, :].expand(-1, feats.shape[1], -1)
        idx_hi = hi[:, None, :].expand(-1, feats.shape[1], -1)
        return torch.gather(feats, 2, idx_lo) * (1 - frac) + torch.gather(feats, 2, idx_hi) * frac

"""Audio encoders: the project's log-mel features as they are, or wav2vec 2.0 over the waveform.

wav2vec 2.0 is torchaudio's architecture (torchaudio.models.wav2vec2_model), built from a preset
(base, large, or a tiny test size) plus overrides, and loaded from a local state_dict the user
provides: there is no hub here. Its 50 Hz output is interpolated to the model's 100 fps.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from animaface.controller.errors import AnimafaceError
from animaface.controller.model.train.config import EncoderConfig
from torch import nn

log = logging.getLogger(__name__)

_BASE: dict[str, Any] = dict(
    extractor_mode="group_norm", extractor_conv_layer_config=None, extractor_conv_bias=False,
    encoder_embed_dim=768, encoder_projection_dropout=0.1, encoder_pos_conv_kernel=128,
    encoder_pos_conv_groups=16, encoder_num_layers=12, encoder_num_heads=12, encoder_attention_dropout=0.1,
    encoder_ff_interm_features=3072, encoder_ff_interm_dropout=0.0, encoder_dropout=0.1,
    encoder_layer_norm_first=False, encoder_layer_drop=0.05, aux_num_out=None,
)
PRESETS: dict[str, dict[str, Any]] = {
    "base": _BASE,
    "large": {**_BASE, "encoder_embed_dim": 1024, "encoder_num_layers": 24, "encoder_num_heads": 16,
              "encoder_ff_interm_features": 4096},
    # same strides as base (320 samples per frame), a few thousand parameters: for tests only
    "tiny": {**_BASE, "extractor_conv_layer_config": [(16, 10, 5)] + [(16, 3, 2)] * 4 + [(16, 2, 2)] * 2,
             "encoder_embed_dim": 32, "encoder_pos_conv_kernel": 16, "encoder_pos_conv_groups": 4,
             "encoder_num_layers": 2, "encoder_num_heads": 2, "encoder_ff_interm_features": 64,
             "encoder_layer_drop": 0.0},
}


class MelEncoder(nn.Module):
    """Identity over the features: (B, T, n_mels) in, the same out."""

    input_kind = "mel"

    def __init__(self, n_mels: int) -> None:
        super().__init__()
        self.dim = n_mels

    def forward(self, x: torch.Tensor, n_frames: int) -> torch.Tensor:
        return x[:, :n_frames]


def _torchaudio_model(args: dict[str, Any]) -> nn.Module:
    try:
        from torchaudio.models import wav2vec2_model
    except ImportError:
        raise AnimafaceError("the wav2vec 2.0 encoder needs torchaudio: pip install 'animaface[train]'") from None
    return wav2vec2_model(**args)


class Wav2Vec2Encoder(nn.Module):
    """wav2vec 2.0 over 16 kHz audio (B, S) → (B, n_frames, D) at the model frame rate."""

    input_kind = "audio"

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        args = {**PRESETS[cfg.preset], **cfg.overrides}
        self.model = _torchaudio_model(args)
        self.dim = int(args["encoder_embed_dim"])
        self.layer = cfg.layer
        if cfg.checkpoint:
            load_wav2vec2_checkpoint(self.model, cfg.checkpoint)
        if cfg.freeze == "all":
            self.model.requires_grad_(False)
        elif cfg.freeze == "feature_extractor":
            self.model.feature_extractor.requires_grad_(False)

    def forward(self, audio: torch.Tensor, n_frames: int) -> torch.Tensor:
        feats, _ = self.model.extract_features(audio, num_layers=self.layer)
        x = feats[-1].transpose(1, 2)  # (B, D, T50)
        x = F.interpolate(x, size=n_frames, mode="linear", align_corners=False)
        return x.transpose(1, 2)


def load_wav2vec2_checkpoint(model: nn.Module, path: str | Path) -> None:
    """Load a local state_dict of torchaudio's Wav2Vec2Model; mismatches are one-line errors.

    Make one on a machine with network access from a torchaudio pipeline, e.g.
    torch.save(torchaudio.pipelines.WAV2VEC2_BASE.get_model().state_dict(), "w2v_base.pt").
    """
    p = Path(path)
    if not p.is_file():
        raise AnimafaceError(f"{p}: wav2vec 2.0 checkpoint not found (give a local .pt state_dict)")
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds here; all mean "not a usable checkpoint"
        raise AnimafaceError(f"{p}: not a readable torch checkpoint ({type(err).__name__})") from None
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatches are raised even when not strict
        detail = next((ln.strip() for ln in str(err).splitlines() if "size mismatch" in ln), str(err)[:200])
        raise AnimafaceError(f"{p}: does not fit the configured wav2vec 2.0 ({detail}); check "
                             "encoder.preset/overrides") from None
    if missing or unexpected:
        raise AnimafaceError(f"{p}: does not fit the configured wav2vec 2.0 ({len(missing)} missing keys, e.g. "
                             f"{missing[:1]}; {len(unexpected)} unexpected, e.g. {unexpected[:1]}); check "
                             "encoder.preset/overrides")
    log.info("loaded wav2vec 2.0 weights from %s", p)


def build_encoder(cfg: EncoderConfig, n_mels: int) -> nn.Module:
    """The configured encoder; `.dim` is its output width, `.input_kind` what it eats."""
    return MelEncoder(n_mels) if cfg.kind == "mel" else Wav2Vec2Encoder(cfg)

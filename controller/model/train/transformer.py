"""The blendshape paper's model: a speech encoder (wav2vec 2.0, or our log-mel) and a cross-modal
transformer decoder that predicts the next blendshape frame from the past ones.

    b̂_t = D(A_1:T, B̂_1:t−1, style)

The decoder's input at frame t is the previous frame's blendshapes (encoded by a Linear) plus a
learnt speaker-style embedding, with a periodic positional encoding (FaceFormer's, which the
paper builds on); causal self-attention runs over those, cross-attention over the projected
audio features, optionally restricted to the audio frames aligned with t (FaceFormer's
alignment bias). With teacher forcing the whole sequence trains in one pass on the true past;
without it (the paper) and at inference, frames are generated one after another.
"""

from __future__ import annotations

import math

import torch
from animaface.controller.model.train.config import ModelConfig
from animaface.controller.model.train.encoders import build_encoder
from animaface.controller.model.train.nets import N_OUT, output_layer
from torch import nn


class PeriodicPositionalEncoding(nn.Module):
    """Sinusoidal encoding that repeats every `period` frames, so long utterances generalise."""

    def __init__(self, d_model: int, period: int, max_frames: int) -> None:
        super().__init__()
        pos = torch.arange(period, dtype=torch.float32)[:, None]
        div = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
        pe = torch.zeros(period, d_model)
        pe[:, 0::2] = torch.sin(pos * div)
        pe[:, 1::2] = torch.cos(pos * div)[:, : d_model // 2]
        reps = max_frames // period + 1
        self.register_buffer("pe", pe.repeat(reps, 1)[None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pe[:, : x.shape[1]]


class CrossModalTransformer(nn.Module):
    """Audio encoder → cross-modal transformer decoder → 52 sigmoid weights, autoregressive."""

    streamable = False

    def __init__(self, cfg: ModelConfig, n_mels: int) -> None:
        super().__init__()
        p = cfg.transformer
        self.encoder = build_encoder(cfg.encoder, n_mels)
        self.input_kind = self.encoder.input_kind
        self.audio_proj = nn.Linear(self.encoder.dim, p.d_model)
        self.bs_in = nn.Linear(N_OUT, p.d_model)
        self.style = nn.Embedding(p.styles, p.d_model)
        self.ppe = PeriodicPositionalEncoding(p.d_model, p.period, p.max_frames)
        layer = nn.TransformerDecoderLayer(p.d_model, p.heads, p.ff, dropout=0.1, batch_first=True)
        self.decoder = nn.TransformerDecoder(layer, p.layers)
        self.out = output_layer(p.d_model)
        self.align_window = p.align_window
        self.teacher_forcing = p.teacher_forcing
        self.lookahead_frames = -1  # the whole utterance
        self.delay_frames = -cfg.lead_frames

    def _memory_mask(self, t_out: int, t_mem: int, device: torch.device) -> torch.Tensor | None:
        if self.align_window is None:
            return None
        i = torch.arange(t_out, device=device)[:, None]
        j = torch.arange(t_mem, device=device)[None, :]
        return (i - j).abs() > self.align_window  # True = may not attend

    def _decode(self, prev: torch.Tensor, memory: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
        """prev (B, t, 52) = frames 0…t−1 shifted right (zeros first) → weights for frames 0…t−1."""
        t = prev.shape[1]
        x = self.ppe(self.bs_in(prev) + self.style(style)[:, None])
        causal = torch.triu(torch.ones(t, t, dtype=torch.bool, device=prev.device), diagonal=1)
        h = self.decoder(x, memory, tgt_mask=causal, memory_mask=self._memory_mask(t, memory.shape[1], prev.device))
        return torch.sigmoid(self.out(h))

    def forward(self, inputs: torch.Tensor, n_frames: int | None = None, targets: torch.Tensor | None = None,
                style: torch.Tensor | None = None) -> torch.Tensor:
        t = inputs.shape[1] if n_frames is None else n_frames
        memory = self.audio_proj(self.encoder(inputs, t))
        b = memory.shape[0]
        if style is None:
            style = torch.zeros(b, dtype=torch.long, device=memory.device)
        style = style.clamp(0, self.style.num_embeddings - 1)
        if self.training and self.teacher_forcing and targets is not None:
            prev = torch.cat([targets.new_zeros(b, 1, N_OUT), targets[:, :-1]], dim=1)
            return self._decode(prev, memory, style)
        return self.generate(memory, style, t)

    def generate(self, memory: torch.Tensor, style: torch.Tensor, t: int) -> torch.Tensor:
        """Frame by frame, each new frame fed back as the next input.

        Incremental: every layer keeps the inputs it has seen (its keys and values for causal
        self-attention), so frame k costs O(k) instead of re-running the whole prefix; the
        result equals `_decode` on the generated sequence (tested)."""
        b = memory.shape[0]
        prev = memory.new_zeros(b, 1, N_OUT)
        st = self.style(style)[:, None]
        caches: list[torch.Tensor | None] = [None] * len(self.decoder.layers)
        w = self.align_window
        outs = []
        for k in range(t):
            x = self.bs_in(prev) + st + self.ppe.pe[:, k:k + 1]
            mem = memory if w is None else memory[:, max(0, k - w): k + w + 1]
            for i, layer in enumerate(self.decoder.layers):
                cache = caches[i]
                caches[i] = kv = x if cache is None else torch.cat([cache, x], dim=1)
                x = _layer_step(layer, x, kv, mem)
            if self.decoder.norm is not None:
                x = self.decoder.norm(x)
            prev = torch.sigmoid(self.out(x))
            outs.append(prev)
        return torch.cat(outs, dim=1)


def _layer_step(layer: nn.TransformerDecoderLayer, x: torch.Tensor, kv: torch.Tensor,
                mem: torch.Tensor) -> torch.Tensor:
    """One new position through a decoder layer, attending to `kv` (its own inputs so far) and `mem`."""
    def ff(h: torch.Tensor) -> torch.Tensor:
        return layer.dropout3(layer.linear2(layer.dropout(layer.activation(layer.linear1(h)))))

    if layer.norm_first:
        kv_n = layer.norm1(kv)
        h = x + layer.dropout1(layer.self_attn(layer.norm1(x), kv_n, kv_n, need_weights=False)[0])
        h = h + layer.dropout2(layer.multihead_attn(layer.norm2(h), mem, mem, need_weights=False)[0])
        return h + ff(layer.norm3(h))
    h = layer.norm1(x + layer.dropout1(layer.self_attn(x, kv, kv, need_weights=False)[0]))
    h = layer.norm2(h + layer.dropout2(layer.multihead_attn(h, mem, mem, need_weights=False)[0]))
    return layer.norm3(h + ff(h))

"""Timing the blendshape paper's configuration in torch: wav2vec 2.0 base + cross-modal transformer,
random weights (its Table 3: model size, parameters, seconds of audio per second)."""

from __future__ import annotations

import time
from typing import Any

import torch
from animaface.controller.errors import AnimafaceError
from animaface.controller.model.train.config import load_config
from animaface.controller.model.train.nets import build_net, count_parameters


def measure_transformer(seconds: float, config: str = "transformer", threads: int = 1) -> dict[str, Any]:
    """Parameters, float32 size and offline audio-seconds per second of the configured transformer."""
    from animaface.controller.model.bench import bench_audio

    try:
        import torchaudio  # noqa: F401
    except ImportError:
        raise AnimafaceError("the blendshape paper's configuration needs torchaudio "
                             "(pip install 'animaface[train]')") from None
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = load_config(config)
    cfg.model.encoder.checkpoint = None  # random weights: timing only
    net = build_net(cfg.model, 80).eval()
    params = count_parameters(net)
    size = sum(p.numel() * p.element_size() for p in net.parameters()) + sum(
        b.numel() * b.element_size() for b in net.buffers())
    audio = torch.from_numpy(bench_audio(seconds))[None]
    n_frames = audio.shape[1] // 160
    with torch.no_grad():
        net(audio[:, :16000], 100)  # warm-up
        t0 = time.perf_counter()
        net(audio, n_frames)
        total = time.perf_counter() - t0
        t0 = time.perf_counter()
        net.encoder(audio, n_frames)
        enc = time.perf_counter() - t0
    return {"config": config, "encoder": f"wav2vec2 {cfg.model.encoder.preset}", "parameters": params,
            "parameter_bytes": size, "audio_s": seconds, "offline_audio_s_per_s": seconds / total,
            "encoder_share": enc / total, "fps": 100, "streaming": None,
            "algorithmic_latency": "whole utterance (non-causal encoder)"}

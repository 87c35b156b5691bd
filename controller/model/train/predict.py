"""Predict with a training run's torch net directly: for the nets ONNX does not carry
(autoregressive, wav2vec 2.0) and for checking a run before export."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from animaface.controller.model.closure import EXPORTED, ClosureDecision
from animaface.controller.model.pairs import Utterance
from animaface.controller.model.smoothing import smooth_offline
from animaface.controller.model.train.data import prepare, whole
from animaface.controller.model.train.nets import has_closure_head
from animaface.controller.model.train.train import load_run


def run_predictor(run_dir: str | Path, smooth: bool = True, closure: ClosureDecision | None = None
                  ) -> Callable[[Utterance], np.ndarray]:
    """A function utterance → (n_frames, 52) weights on the model clock, from `run_dir`'s best.pt,
    through the closure decision an export folds in (`EXPORTED` for a closure-head net, unless
    given) and the offline smoother.

    Voices seen in training use their style embedding; others use style 0."""
    loaded = load_run(run_dir)
    net = loaded.net
    delay = int(net.delay_frames)
    if closure is None:
        closure = EXPORTED if has_closure_head(net) else ClosureDecision()

    def predict(u: Utterance) -> np.ndarray:
        ex = prepare([u], loaded.features, max(delay, 0), loaded.styles)[0]
        b = whole(ex, delay, loaded.features.hop)
        with torch.no_grad():
            out = net(b.inputs(net.input_kind), b.feats.shape[1], None, b.style)[0].numpy()
        idx = np.clip(np.arange(u.n_frames) + delay, 0, out.shape[0] - 1)
        values = closure.apply(np.clip(out[idx], 0.0, 1.0).astype(np.float32))
        return smooth_offline(values) if smooth else values

    return predict

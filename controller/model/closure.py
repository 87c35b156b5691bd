"""The closure decision: how eagerly the lips shut, chosen after training.

The closure head gives mouthClose as a share of jawOpen (the share of the jaw's opening that the
lips cancel; they meet at a share near 1). On a bilabial the net is often unsure — a share of
0.5 to 0.8 leaves the lips millimetres apart — and on /n t d/ it is sometimes a little sure.
`ClosureDecision` maps each frame's share s to σ(gain · (logit s − bias)): gain > 1 makes the
decision steeper, bias < 0 lets a less certain share shut the lips. It moves along one trade —
more bilabials closed, more open frames shut wrongly — without touching the jaw or any other
shape, so a head builder can choose the point without training again.

`animaface export` folds `EXPORTED` into the graphs (for a closure-head net the decision is the
head's mouthClose row scaled by the gain and shifted by the bias: no cost per frame); it was
chosen on the validation voices (docs/model.md). `SpeechModel(closure=…)` and `--closure-gain /
--closure-bias` apply a further decision at run time on top of what the model gives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from animaface.controller.arkit import ARKIT_INDEX
from animaface.controller.errors import AnimafaceError

_JAW, _CLOSE = ARKIT_INDEX["jawOpen"], ARKIT_INDEX["mouthClose"]
_EPS = 1e-9
_SMALL = 8  # rows up to which a plain loop beats numpy


@dataclass(frozen=True)
class ClosureDecision:
    """s → σ(gain · (logit s − bias)) for the closure share s = mouthClose / jawOpen (default: none)."""

    gain: float = 1.0
    bias: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain) and self.gain > 0 and np.isfinite(self.bias)):
            raise AnimafaceError(f"closure decision gain {self.gain}, bias {self.bias}: the gain must be a "
                                 "positive number and the bias finite (gain 1, bias 0: the net's own closures)")

    @property
    def is_identity(self) -> bool:
        return self.gain == 1.0 and self.bias == 0.0

    def apply(self, values: np.ndarray) -> np.ndarray:
        """(…, 52) ARKit weights in [0, 1] → the same with mouthClose decided; changes `values` in place.

        Written as s' = 1 / (1 + e^(gain·bias) · ((1 − s) / s)^gain). A stream's few frames per call
        go through plain floats: on arrays that small numpy's per-call cost is most of the work."""
        if self.is_identity:
            return values
        scale = math.exp(self.gain * self.bias)
        if values.ndim == 2 and values.shape[0] <= _SMALL:
            for row in values:
                jaw, close = row.item(_JAW), row.item(_CLOSE)
                row[_CLOSE] = jaw / (1.0 + scale * (max(jaw - close, 0.0) / max(close, _EPS)) ** self.gain)
            return values
        jaw, close = values[..., _JAW], values[..., _CLOSE]
        odds_open = np.maximum(jaw - close, 0.0) / np.maximum(close, _EPS)  # (1 − s) / s
        values[..., _CLOSE] = jaw / (1.0 + scale * odds_open ** self.gain)
        return values


#: What `animaface export` folds into a model unless told otherwise (chosen on validation voices).
EXPORTED = ClosureDecision(2.0, -0.5)

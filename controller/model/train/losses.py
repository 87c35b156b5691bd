"""The loss: blendshape MSE, the blendshape paper's vertex MSE through a blendshape basis, and a lip-gap term.

The vertex transform is the blendshape paper's transform module with a linear basis: V = V0 + w·D.
In millimetres, so vertex_weight 1.0 and blendshape_weight 0.01 (the paper's λ) weigh a lip
that is a millimetre off far above a blendshape that is 0.01 off.

The aperture term is ours: the lip gap (mm, through the basis) is the one number a robot mouth
must get right at every /p b m/, and a plain blendshape MSE barely sees it (the gap is
37 mm·(jawOpen − mouthClose), so closing needs the two within 0.03 of each other). Frames where
the reference lips are closed weigh `closed_boost` times more, so the rare closures are not
averaged away by the many open frames.

The closure term is ours too: a cross-entropy on the share of the jaw's opening that the lips
cancel (mouthClose / jawOpen, the closure head's output) against whether the reference lips are
shut, on the frames where the reference jaw alone would part them. A gap regression's pull on
that share shrinks with the jaw (the gap is 37 mm·jawOpen·(1 − share)), so a closure on a nearly
shut jaw teaches it little; the cross-entropy's pull does not.

The presence term asks one more output of the streaming net, which multiplies the whole face,
whether speech is heard at all (the frame's phone is not a silence): in pauses, in noise, in
music the mouth should rest, and one confident unit can say so for all 52 shapes at once.

The phone term asks the net's last hidden layer to say which phone it hears (a linear classifier,
trained alongside and thrown away at export): /m/ and /n/ sound alike and look nothing alike,
and a face loss alone gives the net little reason to keep them apart.
"""

from __future__ import annotations

import torch
from animaface.controller.arkit import ARKIT_INDEX
from animaface.controller.data.phonemes import ARPABET, SILENCE
from animaface.controller.model.basis import Basis
from animaface.controller.model.metrics import CLOSED_MM
from torch import nn
from torch.nn import functional as F

_JAW, _CLOSE = ARKIT_INDEX["jawOpen"], ARKIT_INDEX["mouthClose"]
#: The silence class of the phone labels each frame carries (train/data.py's PHONE_INDEX).
SILENCE_INDEX = ARPABET.index(SILENCE)

#: Names of the loss parts, in the order `BlendshapeVertexLoss` returns them (and log.csv holds them).
PARTS = ("bs", "vertex", "aperture", "closure")


class VertexTransform(nn.Module):
    """(B, T, 52) weights → (B, T, N·3) vertex coordinates in mm (a fixed, non-trained map)."""

    def __init__(self, basis: Basis) -> None:
        super().__init__()
        self.register_buffer("neutral", torch.tensor(basis.neutral.reshape(-1), dtype=torch.float32))
        deltas = basis.deltas.reshape(basis.deltas.shape[0], -1)
        self.register_buffer("deltas", torch.tensor(deltas, dtype=torch.float32))

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        return self.neutral + w @ self.deltas


class ApertureTransform(nn.Module):
    """(B, T, 52) weights → (B, T) signed lip gap in mm: the basis's upper minus lower inner lip height."""

    def __init__(self, basis: Basis) -> None:
        super().__init__()
        up, lo = basis.aperture_pair
        self.register_buffer("gap0", torch.tensor(float(basis.neutral[up, 2] - basis.neutral[lo, 2])))
        self.register_buffer("gap", torch.tensor(basis.deltas[:, up, 2] - basis.deltas[:, lo, 2], dtype=torch.float32))

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        return self.gap0 + w @ self.gap


class BlendshapeVertexLoss(nn.Module):
    """Masked λ_bs·MSE(w) + λ_v·MSE(V(w)) + λ_a·boosted MSE(gap(w)) + λ_c·BCE(closure share);
    returns (total, (bs, vertex, aperture, closure))."""

    def __init__(self, bs_weight: float, vertex_weight: float, basis: Basis | None,
                 aperture_weight: float = 0.0, closed_boost: float = 1.0, closure_weight: float = 0.0) -> None:
        super().__init__()
        self.bs_weight, self.vertex_weight, self.aperture_weight = bs_weight, vertex_weight, aperture_weight
        self.closed_boost, self.closure_weight = closed_boost, closure_weight
        self.transform = VertexTransform(basis) if (vertex_weight > 0 and basis is not None) else None
        need_gap = (aperture_weight > 0 or closure_weight > 0) and basis is not None
        self.aperture = ApertureTransform(basis) if need_gap else None

    def forward(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
                ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
        m = mask[..., None]
        count = m.sum().clamp_min(1.0)
        bs = (((pred - target) ** 2) * m).sum() / (count * pred.shape[-1])
        vert = ap = closure = pred.new_zeros(())
        if self.transform is not None:
            dv = self.transform(pred) - self.transform(target)
            vert = ((dv ** 2) * m).sum() / (count * dv.shape[-1])
        if self.aperture is not None:
            ref_gap = self.aperture(target)
            shut = (ref_gap <= CLOSED_MM).float()
            if self.aperture_weight > 0:
                weight = mask * (1.0 + (self.closed_boost - 1.0) * shut)
                ap = (((self.aperture(pred) - ref_gap) ** 2) * weight).sum() / count
            if self.closure_weight > 0:
                # the gap the reference jaw alone would leave: the gap is linear in the weights
                jaw_gap = ref_gap - target[..., _CLOSE] * self.aperture.gap[_CLOSE]
                closure = _closure_bce(pred, shut, mask * (jaw_gap > CLOSED_MM).float())
        total = self.bs_weight * bs + self.vertex_weight * vert + self.aperture_weight * ap
        return total + self.closure_weight * closure, (bs, vert, ap, closure)


def phone_cross_entropy(logits: torch.Tensor, phones: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of (B, T, classes) logits against (B, T) phone classes, −1 left out."""
    if not bool((phones >= 0).any()):
        return logits.new_zeros(())
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), phones.reshape(-1), ignore_index=-1)


def presence_bce(present: torch.Tensor, phones: torch.Tensor) -> torch.Tensor:
    """Mean BCE of the (B, T, 1) speech presence against 'the frame's phone is not a silence', over
    the frames whose phone is known (−1 left out)."""
    known = phones >= 0
    if not bool(known.any()):
        return present.new_zeros(())
    speech = (phones != SILENCE_INDEX).float()
    p = present[..., 0].clamp(1e-6, 1.0 - 1e-6)
    return F.binary_cross_entropy(p[known], speech[known])


def _closure_bce(pred: torch.Tensor, shut: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted mean BCE of mouthClose / jawOpen against `shut`."""
    share = (pred[..., _CLOSE] / pred[..., _JAW].clamp_min(1e-6)).clamp(1e-6, 1.0 - 1e-6)
    bce = F.binary_cross_entropy(share, shut, reduction="none")
    return (bce * weight).sum() / weight.sum().clamp_min(1.0)

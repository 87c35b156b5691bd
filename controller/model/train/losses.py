"""The loss: blendshape MSE plus, as in the first paper, vertex MSE through a blendshape basis.

The vertex transform is the first paper's transform module with a linear basis: V = V0 + w·D.
In millimetres, so vertex_weight 1.0 and blendshape_weight 0.01 (the paper's λ) weigh a lip
that is a millimetre off far above a blendshape that is 0.01 off.
"""

from __future__ import annotations

import torch
from animaface.controller.model.basis import Basis
from torch import nn


class VertexTransform(nn.Module):
    """(B, T, 52) weights → (B, T, N·3) vertex coordinates in mm (a fixed, non-trained map)."""

    def __init__(self, basis: Basis) -> None:
        super().__init__()
        self.register_buffer("neutral", torch.tensor(basis.neutral.reshape(-1), dtype=torch.float32))
        deltas = basis.deltas.reshape(basis.deltas.shape[0], -1)
        self.register_buffer("deltas", torch.tensor(deltas, dtype=torch.float32))

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        return self.neutral + w @ self.deltas


class BlendshapeVertexLoss(nn.Module):
    """Masked λ_bs·MSE(w) + λ_v·MSE(V(w)); returns (total, blendshape part, vertex part)."""

    def __init__(self, bs_weight: float, vertex_weight: float, basis: Basis | None) -> None:
        super().__init__()
        self.bs_weight, self.vertex_weight = bs_weight, vertex_weight
        self.transform = VertexTransform(basis) if (vertex_weight > 0 and basis is not None) else None

    def forward(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m = mask[..., None]
        count = m.sum().clamp_min(1.0)
        bs = (((pred - target) ** 2) * m).sum() / (count * pred.shape[-1])
        if self.transform is None:
            vert = pred.new_zeros(())
        else:
            dv = self.transform(pred) - self.transform(target)
            vert = ((dv ** 2) * m).sum() / (count * dv.shape[-1])
        return self.bs_weight * bs + self.vertex_weight * vert, bs, vert

"""The three losses and their learnable uncertainty weights (Kendall et al.), as the released
code computes them (SimpleBEV's train_nuscenes.py): BCE with pos_weight 2.13 over the valid
cells, a balanced MSE for the centre, an L1 over the vehicle cells, weighted 10 e^-a, 0.5 e^-b,
0.5 e^-c. The paper (Sec. III-E) names the same three terms in other words: cross-entropy for
the segmentation, an L2 centre loss, an L1 offset loss, with learnable uncertainty weights."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

SEG_POS_WEIGHT = 2.13


def seg_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
             pos_weight: float = SEG_POS_WEIGHT) -> torch.Tensor:
    """Binary cross-entropy (positives weighted) averaged over valid cells. All (B, 1, Y, X)."""
    pw = torch.tensor(pos_weight, dtype=logits.dtype, device=logits.device)
    per_cell = F.binary_cross_entropy_with_logits(logits, target, pos_weight=pw, reduction="none")
    return (per_cell * valid).sum() / valid.sum().clamp(min=1.0)


def balanced_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean of the MSE over cells with target > 0.5 and over cells with target < 0.5.

    Either term is skipped when its set is empty (a frame without vehicles).
    """
    err = (pred - target) ** 2
    pos, neg = target > 0.5, target < 0.5
    terms = [err[m].mean() for m in (pos, neg) if m.any()]
    return torch.stack(terms).mean() if terms else err.sum() * 0.0


def offset_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The offset loss (the paper's L_off, an L1): the L1 norm of the 2-vector error per cell
    (|dx| + |dy|), averaged over the cells of ``mask`` (vehicle x valid, as the released code
    takes it; the paper writes a mean over all N pixels). pred/target (B, 2, Y, X), mask
    (B, 1, Y, X)."""
    per_cell = (pred - target).abs().sum(1, keepdim=True)
    return (per_cell * mask).sum() / mask.sum().clamp(min=1.0)


class OEBevSegLoss(nn.Module):
    """10 e^-a CE + 0.5 e^-b L_cen + 0.5 e^-c L_off + 0.5 (a + b + c); a, b, c start at 0."""

    def __init__(self, pos_weight: float = SEG_POS_WEIGHT) -> None:
        super().__init__()
        self.pos_weight = pos_weight
        self.log_vars = nn.Parameter(torch.zeros(3))

    def forward(self, out: dict[str, torch.Tensor], target: dict[str, torch.Tensor]
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``target``: vehicle (B, 1, Y, X), valid (B, 1, Y, X), center (B, 1, Y, X), offset
        (B, 2, Y, X). Returns the total and its parts (detached)."""
        ce = seg_loss(out["seg"].float(), target["vehicle"], target["valid"], self.pos_weight)
        cen = balanced_mse(out["center"].float(), target["center"])
        off = offset_loss(out["offset"].float(), target["offset"],
                          target["vehicle"] * target["valid"])
        a, b, c = self.log_vars
        total = (10 * torch.exp(-a) * ce + 0.5 * torch.exp(-b) * cen + 0.5 * torch.exp(-c) * off
                 + 0.5 * (a + b + c))
        parts = {"ce": ce.detach(), "center": cen.detach(), "offset": off.detach()}
        return total, parts

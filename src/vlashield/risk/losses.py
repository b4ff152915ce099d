"""The risk head's three losses: BCE on horizon risk, masked TTF regression, supervised NT-Xent on z_t."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["bce_loss", "nt_xent_loss", "ttf_loss"]


def bce_loss(logit: torch.Tensor, y: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Binary cross-entropy of logits (B,) against labels y (B,) in {0, 1}, averaged with per-step
    weights (B,) when given (sum w_i l_i / sum w_i; 0 when every weight is 0)."""
    loss = F.binary_cross_entropy_with_logits(logit, y.float(), reduction="none")
    if weight is None:
        return loss.mean()
    return (loss * weight).sum() / weight.sum().clamp_min(1e-9)


def ttf_loss(log_ttf: torch.Tensor, ttf: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Huber loss between predicted log(1 + TTF) and the truth, over steps with a finite TTF only,
    averaged with per-step weights (B,) when given.

    ttf (B,) in steps, NaN where masked (steps of successful episodes). Returns 0 when every step is masked
    (so a batch without failures contributes no gradient rather than NaN).
    """
    keep = torch.isfinite(ttf)
    w = torch.ones_like(log_ttf) if weight is None else weight
    keep = keep & (w > 0)
    if not keep.any():
        return log_ttf.sum() * 0.0
    loss = F.smooth_l1_loss(log_ttf[keep], torch.log1p(ttf[keep]), reduction="none")
    return (loss * w[keep]).sum() / w[keep].sum()


def nt_xent_loss(z: torch.Tensor, labels: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """Supervised NT-Xent (SupCon, Khosla et al. 2020) on embeddings z (B, d) with class labels (B,).

    With u_i = z_i / |z_i| and s_ij = u_i . u_j / temperature, for each anchor i with positives
    P(i) = {p != i : labels_p = labels_i}:

        l_i = -1/|P(i)| * sum_{p in P(i)} log( exp(s_ip) / sum_{a != i} exp(s_ia) )

    averaged over anchors with at least one positive (0 if none has). With exactly one positive per
    anchor this is SimCLR's NT-Xent.
    """
    u = F.normalize(z, dim=1)
    sim = u @ u.T / temperature
    eye = torch.eye(len(z), dtype=torch.bool, device=z.device)
    log_prob = sim - torch.logsumexp(sim.masked_fill(eye, float("-inf")), dim=1, keepdim=True)
    positives = (labels[:, None] == labels[None, :]) & ~eye
    count = positives.sum(1)
    anchors = count > 0
    if not anchors.any():
        return z.sum() * 0.0
    per_anchor = -(log_prob * positives).sum(1)[anchors] / count[anchors]
    return per_anchor.mean()

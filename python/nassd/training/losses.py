"""The NAS training losses (paper §3.4): L = L_z + λ_n L_n (+ λ_c L_c).

- ``L_z = H(Z_2 - Z_gt) + λ_z H(Z_1 - Z_gt)`` with H the smooth L1 (Huber, beta 1) averaged over
  the pixels with ``mindepth <= Z_gt <= D * mindepth`` (finite); Z_1 is MVDNet's depth before
  context aggregation, Z_2 after. In stage 2 (a refined depth is present) the depth term is
  ``H(Z_refined - Z_gt)``, as the authors train the consistency module.
- ``L_n``: smooth L1 between predicted and ground-truth normals (per component, as the
  authors), over the depth-valid pixels whose ground-truth normal is not the zero vector.
- ``L_c``: :func:`nassd_ext.depth_normal_consistency` of the (refined) depth and normal with
  the depth-valid mask (by default only in stage 2).
"""
from __future__ import annotations

from typing import Dict, Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from nassd.models.backend import resolve_ops
from nassd.models.mvdnet import MVDNetOutput


def depth_mask(depth_gt: torch.Tensor, mindepth: float, maxdepth: float) -> torch.Tensor:
    """(B,1,H,W) bool: finite ground truth inside the sweep range [mindepth, maxdepth]."""
    return torch.isfinite(depth_gt) & (depth_gt >= mindepth) & (depth_gt <= maxdepth)


def masked_smooth_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                     beta: float = 1.0) -> torch.Tensor:
    """Mean smooth L1 over the elements where ``mask`` (broadcast to pred) holds; 0 if none.

    Masked-out elements contribute neither value nor gradient (NaN targets there are harmless).
    """
    mask = mask.expand_as(pred)
    target = torch.where(mask, target.to(pred.dtype), pred.detach())
    loss = F.smooth_l1_loss(pred, target, beta=beta, reduction="none")
    loss = torch.where(mask, loss, torch.zeros_like(loss))
    return loss.sum() / mask.sum().clamp(min=1)


class NASLoss(nn.Module):
    """The NAS loss; returns a dict of its terms.

    Args:
        mindepth, num_planes: the sweep range of the model (mask ``mindepth <= Z <= D mindepth``).
        lambda_z: weight of the pre-context depth term (0.7).
        lambda_n: weight of the normal term (3).
        lambda_c: weight of the consistency term (0.1).
        consistency: ``"auto"`` (L_c only when the output has a refined depth), ``True`` or False.
        ops: ``"fused"`` or ``"reference"`` implementation of ``depth_normal_consistency``.
        beta: smooth-L1 threshold of the depth and normal terms.

    ``forward(output, depth_gt, normal_gt=None, K=None)`` with output a
    :class:`~nassd.models.MVDNetOutput`, depth_gt (B,1,H,W) (0/NaN/inf = unknown), normal_gt
    (B,3,H,W) (zero = unknown), K (B,3,3) at image resolution (needed for L_c). Returns
    ``{"depth", "depth_init", "normal", "consistency", "total"}``: ``depth`` the Z_2 (or refined)
    term, ``depth_init`` the unweighted Z_1 term (0 in stage 2), ``normal`` L_n, ``consistency``
    L_c (0 when off), ``total`` the weighted sum.
    """

    def __init__(self, mindepth: float = 0.5, num_planes: int = 64, lambda_z: float = 0.7,
                 lambda_n: float = 3.0, lambda_c: float = 0.1, consistency="auto",
                 ops: str = "fused", beta: float = 1.0):
        super().__init__()
        resolve_ops(ops)
        if consistency not in ("auto", True, False):
            raise ValueError(f"consistency must be 'auto', True or False, got {consistency!r}")
        self.mindepth, self.maxdepth = float(mindepth), float(mindepth) * num_planes
        self.lambda_z, self.lambda_n, self.lambda_c = lambda_z, lambda_n, lambda_c
        self.consistency, self.ops, self.beta = consistency, ops, beta

    def forward(self, output: MVDNetOutput, depth_gt: torch.Tensor,
                normal_gt: Optional[torch.Tensor] = None,
                K: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        self._check(output, depth_gt, normal_gt)
        mask = depth_mask(depth_gt, self.mindepth, self.maxdepth)
        zero = output.depth.new_zeros(())
        terms = {"depth": zero, "depth_init": zero, "normal": zero, "consistency": zero}
        stage2 = output.refined_depth is not None
        if stage2:
            terms["depth"] = masked_smooth_l1(output.refined_depth, depth_gt, mask, self.beta)
        else:
            terms["depth"] = masked_smooth_l1(output.depth, depth_gt, mask, self.beta)
            terms["depth_init"] = masked_smooth_l1(output.depth_init, depth_gt, mask, self.beta)
        normal = output.final_normal
        if normal_gt is not None and normal is not None:
            has_normal = ((normal_gt != 0).any(1, keepdim=True)
                          & torch.isfinite(normal_gt).all(1, keepdim=True))
            terms["normal"] = masked_smooth_l1(normal, normal_gt, mask & has_normal, self.beta)
        use_c = stage2 if self.consistency == "auto" else bool(self.consistency)
        if use_c and self.lambda_c != 0:
            if K is None or normal is None:
                raise ValueError("the consistency term needs K and a predicted normal")
            depth = output.final_depth
            depth = depth if depth.dtype == torch.float64 else depth.float()
            terms["consistency"] = resolve_ops(self.ops).depth_normal_consistency(
                depth, normal.to(depth.dtype), K.to(depth.dtype), mask=mask.to(depth.dtype))
        terms["total"] = (terms["depth"] + self.lambda_z * terms["depth_init"]
                          + self.lambda_n * terms["normal"] + self.lambda_c * terms["consistency"])
        return terms

    @staticmethod
    def _check(output, depth_gt, normal_gt) -> None:
        shape = tuple(output.depth.shape)
        if not isinstance(depth_gt, torch.Tensor) or tuple(depth_gt.shape) != shape:
            raise ValueError(f"depth_gt must be (B,1,H,W) = {shape}, got "
                             f"{tuple(getattr(depth_gt, 'shape', ()))}")
        if normal_gt is not None and tuple(normal_gt.shape) != (shape[0], 3) + shape[2:]:
            raise ValueError(f"normal_gt must be (B,3,H,W) = {(shape[0], 3) + shape[2:]}, got "
                             f"{tuple(normal_gt.shape)}")

"""NASModel: MVDNet plus the optional consistency module (the two training stages of NAS)."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

from nassd.models.consistency import ConsistencyModule
from nassd.models.mvdnet import MVDNet, MVDNetOutput


class NASModel(nn.Module):
    """The full NAS network.

    Stage 1 (``consistency=None``): MVDNet alone, trained with L_z + λ_n L_n.
    Stage 2: MVDNet (frozen by default: evaluated without gradients and kept in eval mode, as the
    authors train the consistency module on a fixed MVDNet) followed by the consistency module,
    which fills ``refined_depth`` and ``refined_normal``; trained with L_c added.

    ``normals_only`` (stage 1) trains NNet alone on a trained depth network: everything else
    runs without gradients and in eval mode, so the depth outputs stay exactly those of the
    weights it started from (in stage 1 the depth does not depend on NNet).

    Args:
        mvdnet: the depth/normal network (``with_nnet=True`` for stage 2).
        consistency: the consistency module, or None for stage 1.
        freeze_mvdnet: run MVDNet without gradients in stage 2 (default True).
        normals_only: stage 1: train only NNet (default False).
    """

    def __init__(self, mvdnet: MVDNet, consistency: Optional[ConsistencyModule] = None,
                 freeze_mvdnet: bool = True, normals_only: bool = False):
        super().__init__()
        if consistency is not None and mvdnet.nnet is None:
            raise ValueError("the consistency module needs normals: build mvdnet with "
                             "with_nnet=True")
        if normals_only and (consistency is not None or mvdnet.nnet is None):
            raise ValueError("normals_only trains NNet of a stage-1 model: build it with "
                             "stage=1 and with_nnet=True")
        self.mvdnet, self.consistency = mvdnet, consistency
        self.freeze_mvdnet = bool(freeze_mvdnet and consistency is not None)
        mvdnet.depth_frozen = bool(normals_only)

    @classmethod
    def build(cls, stage: int = 1, consistency_base: int = 32, consistency_levels: int = 4,
              with_image: bool = False, normals_only: bool = False,
              **mvdnet_kwargs) -> "NASModel":
        """A model for ``stage`` 1 or 2 from MVDNet's keyword arguments."""
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        mvdnet = MVDNet(**mvdnet_kwargs)
        consistency = (ConsistencyModule(mvdnet.max_depth, consistency_base, consistency_levels,
                                         with_image) if stage == 2 else None)
        return cls(mvdnet, consistency, normals_only=normals_only)

    @property
    def normals_only(self) -> bool:
        """Whether only NNet trains (the rest of MVDNet runs without gradients)."""
        return self.mvdnet.depth_frozen

    @property
    def stage(self) -> int:
        return 1 if self.consistency is None else 2

    def configure(self, ops: Optional[str] = None, checkpoint: Optional[bool] = None,
                  efficient: Optional[bool] = None) -> "NASModel":
        """Switch ops / checkpointing / the efficient formulation of MVDNet (see
        :meth:`MVDNet.configure`); returns self."""
        self.mvdnet.configure(ops=ops, checkpoint=checkpoint, efficient=efficient)
        return self

    def train(self, mode: bool = True) -> "NASModel":
        super().train(mode)
        if self.freeze_mvdnet or self.normals_only:
            self.mvdnet.eval()
        if self.normals_only:
            self.mvdnet.nnet.train(mode)
        return self

    def trainable_parameters(self):
        """The parameters the current stage trains."""
        if self.normals_only:
            return self.mvdnet.nnet.parameters()
        return (self.consistency if self.freeze_mvdnet else self).parameters()

    def forward(self, ref_image: torch.Tensor, src_images: torch.Tensor, K: torch.Tensor,
                src_T_ref: torch.Tensor, return_probability: bool = False) -> MVDNetOutput:
        """As :meth:`MVDNet.forward`; stage 2 also fills ``refined_depth``/``refined_normal``."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_mvdnet):
            out = self.mvdnet(ref_image, src_images, K, src_T_ref, return_probability)
        if self.consistency is not None:
            image = ref_image if self.consistency.with_image else None
            out.refined_depth, out.refined_normal = self.consistency(out.depth, out.normal, image)
        return out

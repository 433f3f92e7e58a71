"""MVDNet: DPSNet-based multi-view depth with the NNet normal branch (paper §3, Fig. 2)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn

from nassd.models.backend import OPS, checkpointed, resolve_ops
from nassd.models.context import ContextAggregation
from nassd.models.cost_volume import CostAggregation, plane_depths, scale_intrinsics
from nassd.models.features import SPPFeatureExtractor
from nassd.models.inputs import check_mvs_inputs
from nassd.models.nnet import AUTHORS_DILATIONS, PAPER_DILATIONS, NormalHead
from nassd.models.regression import soft_argmin_depth

# Features are at 1/4 of the image (two stride-2 convs).
FEATURE_STRIDE = 4
# An aggregated volume: one tensor, or its channel parts (the efficient formulation).
Volume = Union[torch.Tensor, Tuple[torch.Tensor, ...]]


@dataclass
class MVDNetOutput:
    """What the networks return. Depths (B,1,H,W) in metres, normals (B,3,H,W) unit vectors in
    reference-camera coordinates, all at image resolution, float32 (float64 for a float64 model).

    Attributes:
        depth_init: depth from the aggregated cost before context aggregation (Z_1 of the loss).
        depth: depth after context aggregation (Z_2), the network's depth.
        normal: NNet's normal map (None for ``with_nnet=False``).
        refined_depth: the consistency module's depth (stage 2, :class:`NASModel`), else None.
        refined_normal: the consistency module's normal (stage 2), else None.
        probability: (B,D,H,W) softmax over the planes of the final cost, if asked for.
    """

    depth_init: torch.Tensor
    depth: torch.Tensor
    normal: Optional[torch.Tensor] = None
    refined_depth: Optional[torch.Tensor] = None
    refined_normal: Optional[torch.Tensor] = None
    probability: Optional[torch.Tensor] = None

    @property
    def final_depth(self) -> torch.Tensor:
        """The best depth available: refined if present, else ``depth``."""
        return self.refined_depth if self.refined_depth is not None else self.depth

    @property
    def final_normal(self) -> Optional[torch.Tensor]:
        """The best normal map available: refined if present, else ``normal``."""
        return self.refined_normal if self.refined_normal is not None else self.normal


def _add(a: Volume, b: Volume) -> Volume:
    """Sum of two volumes, each a tensor or a tuple of channel parts."""
    return a + b if isinstance(a, torch.Tensor) else tuple(x + y for x, y in zip(a, b))


def _divide(a: Volume, n: int) -> Volume:
    return a / n if isinstance(a, torch.Tensor) else tuple(x / n for x in a)


class MVDNet(nn.Module):
    """Multi-view depth and normal network of NAS (DPSNet + NNet).

    Pipeline: SPP features at 1/4 resolution for the reference and every source view; for each
    source view a plane-sweep volume over ``num_planes`` fronto-parallel planes uniform in inverse
    depth (``plane_sweep_volume``, ``cost_mode``), aggregated by DPSNet's 3D blocks; the per-view
    costs and aggregated features are averaged over the views; the cost gives ``depth_init`` by
    soft-argmin, context aggregation (``slice_net`` with the reference features) refines it to
    ``depth``; NNet turns the averaged features plus voxel coordinates into normals.

    Args:
        num_planes: D, the number of depth hypotheses (>= 8 with NNet).
        mindepth: nearest depth of the sweep range; planes at ``mindepth * D / k``.
        feature_channels: channels of the SPP features (32: authors').
        feature_base, feature_blocks: width and block counts of the SPP extractor (authors':
            32, (3, 16, 3, 3)); smaller values make a model for CPU tests.
        volume_channels: width of the 3D aggregation (32).
        context_widths, context_dilations: the context network's hidden widths and dilations.
        nnet_channels, nnet_widths, nnet_dilations: NNet's 3D width, slice-network widths and
            dilations (``PAPER_DILATIONS`` = (1,2,4,6,8,1,1) or ``AUTHORS_DILATIONS``).
        cost_mode: ``"concat"`` (DPSNet/NAS) or ``"correlation"`` (``groups`` channels).
        groups: groups of the correlation volume; must divide ``feature_channels``.
        ops: ``"fused"`` (nassd_ext kernels) or ``"reference"`` (pure torch).
        checkpoint: activation checkpointing of the feature stages, the 3D blocks (the cost
            volume is rebuilt inside the first one), the slice networks and the
            full-resolution softmax.
        with_nnet: build the normal branch.
        efficient: the memory-efficient formulation of the same function (see
            :class:`~nassd.models.cost_volume.CostAggregation` and
            :class:`~nassd.models.nnet.NormalHead`): the concat volume, NNet's input
            concatenation and its coordinate volume never exist, and under checkpointing the
            3D layers keep only dres0's and dres4's outputs between forward and backward.
            Same parameters and outputs; a switch like ``ops`` and ``checkpoint``.

    Inputs must have H and W divisible by 4 (checked).
    """

    def __init__(self, num_planes: int = 64, mindepth: float = 0.5, feature_channels: int = 32,
                 feature_base: int = 32, feature_blocks: Sequence[int] = (3, 16, 3, 3),
                 volume_channels: int = 32,
                 context_widths: Sequence[int] = (128, 128, 128, 96, 64, 32),
                 context_dilations: Sequence[int] = AUTHORS_DILATIONS,
                 nnet_channels: int = 32, nnet_widths: Sequence[int] = (96, 96, 96, 64, 64, 32),
                 nnet_dilations: Sequence[int] = PAPER_DILATIONS, cost_mode: str = "concat",
                 groups: int = 8, ops: str = "fused", checkpoint: bool = False,
                 with_nnet: bool = True, efficient: bool = False):
        super().__init__()
        resolve_ops(ops)
        if num_planes < (8 if with_nnet else 2):
            raise ValueError(f"num_planes must be >= {8 if with_nnet else 2}"
                             f"{' (NNet halves the planes three times)' if with_nnet else ''}, "
                             f"got {num_planes}")
        if not mindepth > 0:
            raise ValueError(f"mindepth must be positive, got {mindepth}")
        if cost_mode == "correlation" and (groups < 1 or feature_channels % groups):
            raise ValueError(f"groups must divide feature_channels={feature_channels}, "
                             f"got {groups}")
        self.num_planes, self.mindepth = int(num_planes), float(mindepth)
        self.ops, self.checkpoint = ops, bool(checkpoint)
        # Set by NASModel(normals_only=True): all but NNet run without gradients.
        self.depth_frozen = False
        self.features = SPPFeatureExtractor(feature_channels, feature_base, feature_blocks)
        self.aggregation = CostAggregation(feature_channels, volume_channels, cost_mode, groups)
        self.context = ContextAggregation(feature_channels, context_widths, context_dilations)
        self.nnet = (NormalHead(self.aggregation.out_channels, nnet_channels, nnet_widths,
                                nnet_dilations) if with_nnet else None)
        self.configure(ops=ops, checkpoint=checkpoint, efficient=efficient)
        self.init_weights()

    @property
    def max_depth(self) -> float:
        """Depth of the farthest finite plane, ``mindepth * num_planes``."""
        return self.mindepth * self.num_planes

    def configure(self, ops: Optional[str] = None, checkpoint: Optional[bool] = None,
                  efficient: Optional[bool] = None) -> "MVDNet":
        """Switch the ops implementation, checkpointing and/or the efficient formulation of
        every part; returns self."""
        if ops is not None and ops not in OPS:
            resolve_ops(ops)  # raises the error naming the choices
        for m in self.modules():
            if ops is not None and hasattr(m, "ops"):
                m.ops = ops
            if checkpoint is not None and hasattr(m, "checkpoint"):
                m.checkpoint = bool(checkpoint)
            if efficient is not None and hasattr(m, "efficient"):
                m.efficient = bool(efficient)
        return self

    def init_weights(self) -> None:
        """The authors' initialisation: Xavier-uniform convs, unit BatchNorm, zero biases."""
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d)):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.modules.batchnorm._BatchNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def plane_depths(self, batch: int, device=None, dtype=torch.float32) -> torch.Tensor:
        """(batch, D) depths of the sweep planes (plane 0 at infinity)."""
        return plane_depths(self.num_planes, self.mindepth, batch, dtype, device)

    def forward(self, ref_image: torch.Tensor, src_images: torch.Tensor, K: torch.Tensor,
                src_T_ref: torch.Tensor, return_probability: bool = False) -> MVDNetOutput:
        """Depth and normals of the reference view.

        Args:
            ref_image: (B,3,H,W) reference image, H and W divisible by 4.
            src_images: (B,S,3,H,W) source images, S >= 1.
            K: (B,3,3) intrinsics at image resolution (shared by all views).
            src_T_ref: (B,S,4,4) or (B,S,3,4) poses, ``X_src = R X_ref + t``.
            return_probability: also return the (B,D,H,W) plane distribution.
        """
        check_mvs_inputs(ref_image, src_images, K, src_T_ref, FEATURE_STRIDE)
        B = src_images.shape[0]
        geometry_dtype = torch.float64 if ref_image.dtype == torch.float64 else torch.float32
        K4 = scale_intrinsics(K.to(geometry_dtype), FEATURE_STRIDE)
        depths = self.plane_depths(B, ref_image.device, geometry_dtype)
        grad = torch.is_grad_enabled()
        with torch.set_grad_enabled(grad and not self.depth_frozen):
            depth_init, depth, probability, volume = self._depth(
                ref_image, src_images, K4, src_T_ref, depths, return_probability)
        normal = None
        if self.nnet is not None:
            normal = self.nnet(volume, depths, K4, out_factor=FEATURE_STRIDE)
        return MVDNetOutput(depth_init=depth_init, depth=depth, normal=normal,
                            probability=probability)

    def _depth(self, ref_image, src_images, K4, src_T_ref, depths, return_probability):
        """(depth_init, depth, probability, NNet's volume or None): all but NNet."""
        S = src_images.shape[1]
        geometry_dtype = depths.dtype
        ref_feat = self.features(ref_image)
        cost = volume = None
        for j in range(S):
            src_feat = self.features(src_images[:, j])
            cost_j, volume_j = self.aggregation(ref_feat, src_feat.to(ref_feat.dtype), K4,
                                                src_T_ref[:, j].to(geometry_dtype), depths)
            # DPSNet averages the per-view costs after the 3D aggregation; the aggregated
            # features for NNet are averaged too (the authors summed them).
            cost = cost_j if cost is None else cost + cost_j
            if self.nnet is not None:
                volume = volume_j if volume is None else _add(volume, volume_j)
        if S > 1:
            cost = cost / S
            volume = _divide(volume, S) if volume is not None else None
        # The reference's full-resolution (B,D,H,W) softmax is recomputed in backward under
        # checkpointing; the fused op keeps only the low-resolution cost by itself.
        def regress(c, with_probability=False):
            return soft_argmin_depth(c, depths, FEATURE_STRIDE, self.ops, with_probability)

        recompute = self.checkpoint and self.ops == "reference"
        depth_init, _ = checkpointed(recompute, None, regress, cost)
        cost = self.context(cost, ref_feat)
        depth, probability = checkpointed(recompute, None, regress, cost, return_probability)
        return depth_init, depth, probability, volume

"""The NAS networks: MVDNet (DPSNet + NNet), the consistency module and their parts.

``ops="fused"`` runs the nassd_ext kernels, ``ops="reference"`` the pure-torch definitions; the
parameters are the same, so a state dict moves between them.
"""
from .backend import OPS, SliceNet, resolve_ops
from .consistency import ConsistencyModule
from .context import ContextAggregation
from .cost_volume import CostAggregation, plane_depths, scale_intrinsics, voxel_coordinates
from .features import SPPFeatureExtractor
from .mvdnet import FEATURE_STRIDE, MVDNet, MVDNetOutput
from .nas import NASModel
from .nnet import AUTHORS_DILATIONS, PAPER_DILATIONS, NormalHead
from .regression import plane_probability, soft_argmin_depth, upsample_to_image

__all__ = ["MVDNet", "MVDNetOutput", "NASModel", "ConsistencyModule", "NormalHead",
           "SPPFeatureExtractor", "CostAggregation", "ContextAggregation", "SliceNet",
           "plane_depths", "scale_intrinsics", "voxel_coordinates", "soft_argmin_depth",
           "upsample_to_image", "plane_probability", "resolve_ops", "OPS", "FEATURE_STRIDE", "PAPER_DILATIONS",
           "AUTHORS_DILATIONS"]

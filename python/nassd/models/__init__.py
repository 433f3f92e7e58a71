"""The NAS networks: MVDNet (DPSNet + NNet), the consistency module and their parts.

``ops="fused"`` runs the nassd_ext kernels, ``ops="reference"`` the pure-torch definitions; the
parameters are the same, so a state dict moves between them.
"""
from nassd.models.backend import OPS, SliceNet, resolve_ops
from nassd.models.consistency import ConsistencyModule
from nassd.models.context import ContextAggregation
from nassd.models.cost_volume import (CostAggregation, plane_depths, scale_intrinsics,
                                      voxel_coordinates)
from nassd.models.features import SPPFeatureExtractor
from nassd.models.mvdnet import FEATURE_STRIDE, MVDNet, MVDNetOutput
from nassd.models.nas import NASModel
from nassd.models.nnet import AUTHORS_DILATIONS, PAPER_DILATIONS, NormalHead
from nassd.models.regression import plane_probability, soft_argmin_depth, upsample_to_image

__all__ = ["MVDNet", "MVDNetOutput", "NASModel", "ConsistencyModule", "NormalHead",
           "SPPFeatureExtractor", "CostAggregation", "ContextAggregation", "SliceNet",
           "plane_depths", "scale_intrinsics", "voxel_coordinates", "soft_argmin_depth",
           "upsample_to_image", "plane_probability", "resolve_ops", "OPS", "FEATURE_STRIDE", "PAPER_DILATIONS",
           "AUTHORS_DILATIONS"]

"""nassd_ext: the fused plane-sweep, slice-network, consistency and soft-argmin ops of nassd.

``nassd_ext.<op>`` runs the C++/CUDA kernels (``torch.ops.nassd.<op>``);
``nassd_ext.reference.<op>`` is the same op in pure torch, which defines its semantics.
"""
from . import reference
from ._loader import available, build_info
from .ops import (depth_normal_consistency, normalized_slice_sum, plane_sweep_volume, slice_net,
                  soft_argmin_depth)

if available():
    from . import _registrations  # noqa: F401

__version__ = "0.1.0"
__all__ = ["plane_sweep_volume", "slice_net", "normalized_slice_sum", "depth_normal_consistency",
           "soft_argmin_depth", "build_info", "available", "reference"]

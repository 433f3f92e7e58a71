"""nassd: normal-assisted multi-view stereo — depth and surface normals from posed images.

The pipeline (models, losses, data, training, evaluation, inference) on top of the fused ops of
:mod:`nassd_ext`. Conventions: DESIGN.md §2.
"""
__version__ = "0.1.0"

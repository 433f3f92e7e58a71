"""Reconstruction from photos: COLMAP models and SfM (``colmap``), per-view outputs
(``view_outputs``), depth-map fusion into one cloud (``fusion``), and the whole route from a
folder of photos to a fused cloud (``reconstruct``)."""
from nassd.mvs.reconstruct import reconstruct

__all__ = ["reconstruct"]

"""The built-in synthetic data: random scenes rendered with exact depth, normals and poses.

``scene`` ray-casts rooms of boxes and spheres; ``textures`` paints them (solid patterns, or
photographs); ``cameras`` places the views; ``photo`` builds the photographic scenes and camera
paths; ``realism`` switches on what brings those closer to real captures: area lights
(``lighting``) and per-view camera effects (``photometric``); ``dataset`` writes a data set in
the DeMoN layout (``nassd synth``).
"""
from nassd.data.synthetic.dataset import TEXTURE_STYLES, write_synthetic_dataset

__all__ = ["TEXTURE_STYLES", "write_synthetic_dataset"]

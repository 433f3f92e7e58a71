"""Checks of cameras read from files: intrinsics of the form of DESIGN.md §2 and rigid poses.

A negative focal length mirrors the image, a skew entry is ignored by the kernels (they invert
``K`` in closed form), and a pose whose rotation is singular, scaled or a reflection moves
points to the wrong pixels: each gives a wrong depth map without any error, so the readers
refuse them, naming the file.
"""

from __future__ import annotations

import numpy as np

from nassd.data.geometry import is_rigid


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    """Refuse a (3, 3) K that is not ``[[fx,0,cx],[0,fy,cy],[0,0,1]]`` with fx, fy > 0."""
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{where}: focal lengths must be positive pixels, got fx={fx:g}, "
                         f"fy={fy:g}")
    scale = max(fx, fy)
    if abs(K[0, 1]) > 1e-9 * scale or abs(K[1, 0]) > 1e-9 * scale or \
            not np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-9):
        raise ValueError(f"{where}: K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew), got "
                         f"rows {K.tolist()}")
    return K


def check_rigid(T: np.ndarray, where: str) -> np.ndarray:
    """Refuse a finite (4, 4) pose whose 3x3 part is not a rotation (:func:`is_rigid`)."""
    if not is_rigid(T):
        R = T[:3, :3]
        raise ValueError(f"{where}: not a rigid pose: R must be a rotation (R R^T = I, "
                         f"det R = +1), got det R = {np.linalg.det(R):.3g}, max |R R^T - I| = "
                         f"{np.abs(R @ R.T - np.eye(3)).max():.3g}")
    return T

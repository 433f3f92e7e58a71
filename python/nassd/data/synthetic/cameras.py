"""Random cameras of the synthetic scenes: rotations, intrinsics, look-at poses, free space.

Poses are world-to-camera (DESIGN.md §2), OpenCV axes (x right, y down, z forward); the world is
z up, a room's floor at z = 0.
"""

from __future__ import annotations

import numpy as np

from nassd.data.synthetic.scene import Scene


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def yaw_rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_intrinsics(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Pinhole K with a horizontal field of view of about 53-67 degrees, centre near the middle."""
    f = width * rng.uniform(0.75, 1.0)
    cx = (width - 1) / 2 + rng.uniform(-0.02, 0.02) * width
    cy = (height - 1) / 2 + rng.uniform(-0.02, 0.02) * height
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def look_at(center: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-to-camera (4, 4) pose of a camera at ``center`` looking at ``target``, z up.

    OpenCV axes: z forward, x = z x up (right), y = z x x (down); ``roll`` in radians about z.
    """
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    P = np.eye(4)
    P[:3, :3], P[:3, 3] = R, -R @ center
    return P


def free_space(scene: Scene, point: np.ndarray, margin: float) -> bool:
    """Whether ``point`` is inside the room and ``margin`` metres clear of every object."""
    inside_room = ((point > margin) & (point < scene.room.size - margin)).all()
    return bool(inside_room and not any(o.contains(point, margin) for o in scene.objects))

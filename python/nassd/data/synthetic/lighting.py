"""Shading of the synthetic scenes by area lights: Lambertian, inverse-square falloff, shadows.

A light is a square panel facing down (a ceiling light; in the open layout a large, high one),
sampled at a fixed grid of points, so its shadows are soft and the shading is a function of the
surface point alone: every view of a scene sees the same shading (no per-view term). The
irradiance at a point x with unit normal n (facing the camera) is::

    E(x) = ambient + sum_lights sum_samples (power / S) * max(0, n . l) * max(0, -m . l)
           * V(x, y) / |y - x|^2,        l = (y - x) / |y - x|

over the S sample points y of each light, m its normal (down), V 1 where no object lies between
x and y. ``power`` is set so that a surface facing the light at ``reach`` metres straight below
it gets ``E = 1`` (:func:`light_power`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_DOWN = np.array([0.0, 0.0, -1.0])
# A shadow ray from a light sample to a surface point hits that surface at t = 1; an occluder
# counts only before it (the margin absorbs rounding at the surface itself).
_SHADOW_MARGIN = 1e-4


@dataclass
class AreaLight:
    """A square light centred at ``center`` (3,), ``size`` metres a side, in the plane z = const,
    emitting downwards; ``power`` scales its irradiance (see the module docstring); the square
    is sampled on a ``grid`` x ``grid`` set of cell centres."""

    center: np.ndarray
    size: float
    power: float
    grid: int = 3

    def samples(self) -> np.ndarray:
        """(grid^2, 3) sample points: the cell centres of the square."""
        offsets = (np.arange(self.grid) + 0.5) / self.grid - 0.5
        dx, dy = np.meshgrid(offsets * self.size, offsets * self.size, indexing="ij")
        return self.center + np.stack([dx.ravel(), dy.ravel(), np.zeros(dx.size)], axis=1)


def light_power(reach: float, ambient: float) -> float:
    """The power giving E = 1 on a surface facing the light at ``reach`` metres below it."""
    return (1.0 - ambient) * reach ** 2


def irradiance(lights: list[AreaLight], ambient: float, occluders: list, points: np.ndarray,
               normals: np.ndarray) -> np.ndarray:
    """E(x) of the module docstring at (N, 3) world ``points`` with unit ``normals`` (N, 3).

    ``occluders``: primitives with ``distance(origin, dirs)`` (scene.py) that cast shadows.
    Returns (N,) float64.
    """
    total = np.full(len(points), float(ambient))
    for light in lights:
        samples = light.samples()
        for y in samples:
            to_light = y - points
            r2 = np.einsum("ij,ij->i", to_light, to_light)
            l = to_light / np.sqrt(r2)[:, None]
            cosine = np.clip(np.einsum("ij,ij->i", normals, l), 0.0, None)
            emitted = np.clip(-(l @ _DOWN), 0.0, None)
            lit = cosine * emitted > 0
            visible = np.ones(len(points), bool)
            if lit.any() and occluders:
                # rays from the light sample towards the points: t = 1 at the point
                dirs = -to_light[lit]
                t = np.min(np.stack([o.distance(y, dirs) for o in occluders]), axis=0)
                visible[np.nonzero(lit)[0]] = t >= 1.0 - _SHADOW_MARGIN
            total += light.power / len(samples) * cosine * emitted * visible / r2
    return total

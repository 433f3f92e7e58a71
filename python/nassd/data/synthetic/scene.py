"""Analytic scenes for the synthetic dataset: a room of planes, boxes and spheres, ray cast exactly.

A scene is a list of primitives (the room's six inner walls, oriented boxes, spheres). Each
primitive gives its ray distances (``distance``) and, at the hit points, the outward (room:
inward) normal, texture coordinates in its own frame, a surface index and the axis of its frame
nearest to the normal (``surface_at``). Textures are functions of the surface point: solid ones
of the 3D point in the primitive's frame (no seams), photographs (textures.py) of the two
coordinates across the normal axis (planar mapping: exact on planes, a cube mapping on
spheres). Shading is Lambertian under a directional light, or, when the scene has ``lights``,
under area lights with inverse-square falloff and shadows (lighting.py); both are
view-independent, so the views of a scene are photometrically consistent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nassd.data.synthetic.lighting import AreaLight, irradiance
from nassd.data.synthetic.photometric import linear_to_srgb, srgb_to_linear
from nassd.data.synthetic.textures import sample_photo

_EPS = 1e-9
_GREY = np.array([0.299, 0.587, 0.114])            # Rec. 601 luma weights


# Reductions over the 3 columns of an (N, 3) array, written out: numpy's axis=1 reductions over
# so short an axis are several times slower than element-wise ops.
def _min3(a: np.ndarray) -> np.ndarray:
    return np.minimum(np.minimum(a[:, 0], a[:, 1]), a[:, 2])


def _max3(a: np.ndarray) -> np.ndarray:
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])


def _argmax3(a: np.ndarray) -> np.ndarray:
    return np.where(a[:, 0] >= a[:, 1], np.where(a[:, 0] >= a[:, 2], 0, 2),
                    np.where(a[:, 1] >= a[:, 2], 1, 2))


@dataclass
class Texture:
    """A deterministic texture. ``kind`` is ``"constant"`` (textureless), ``"sinusoids"``,
    ``"checker"``, ``"noise"`` (solid) or ``"photo"`` (planar); ``colors`` (k, 3) in [0, 1];
    ``params`` depend on the kind."""

    kind: str
    colors: np.ndarray
    params: dict = field(default_factory=dict)

    def albedo(self, coords: np.ndarray, axis: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Albedo at surface points.

        Args:
            coords: (M, 3) texture coordinates in metres. axis: (M,) the normal's axis of the
                primitive frame (planar mapping). footprint: (M,) metres of surface one pixel
                covers (the mip level of photographs).
        Returns:
            (M, 3) RGB albedo.
        """
        base = np.broadcast_to(self.colors[0], coords.shape).copy()
        if self.kind == "constant":
            return base
        if self.kind == "photo":
            return self._photo(coords, axis, footprint)
        if self.kind == "sinusoids":
            # sum_k a_k sin(2 pi f_k (w_k . p) + phi_k) c_k, w_k unit directions
            p = self.params
            waves = np.sin(2 * np.pi * (coords @ (p["directions"] * p["frequencies"][:, None]).T)
                           + p["phases"])
            return base + waves @ (p["amplitudes"][:, None] * self.colors[1:])
        if self.kind == "checker":
            cells = np.floor(coords / self.params["size"]).astype(np.int64) @ np.ones(3, np.int64) % 2
            return np.where(cells[:, None] == 1, self.colors[1], base)
        if self.kind == "noise":
            value = sum(weight * _value_noise(coords * (2.0 ** octave) / self.params["cell"],
                                              self.params["seed"] + octave)
                        for octave, weight in enumerate((0.5, 0.3, 0.2)))
            return base + (value[:, None] - 0.5) * 2.0 * (self.colors[1] - base)
        raise ValueError(f"unknown texture kind {self.kind!r}")

    def _photo(self, coords: np.ndarray, axis: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        # Planar coordinates (s, t): the two frame axes after the normal's, rotated by the
        # texture's angle and shifted; a texel covers params["texel"] metres.
        p = self.params
        rows = np.arange(len(coords))
        s = coords[rows, (axis + 1) % 3]
        t = coords[rows, (axis + 2) % 3]
        c, n = np.cos(p["angle"]), np.sin(p["angle"])
        s, t = c * s - n * t + p["offset"][0], n * s + c * t + p["offset"][1]
        level = np.log2(np.maximum(footprint / p["texel"], 1e-9))
        color = sample_photo(p["photo"], p["crop"], s / p["texel"], t / p["texel"], level)
        # colour jitter: saturation about the grey value, then a per-channel gain
        gray = color @ _GREY
        color = (gray[:, None] + p["saturation"] * (color - gray[:, None])) * self.colors[0]
        # high-frequency detail: a second photo's grey value at a finer scale, multiplied in
        detail = sample_photo(p["detail"], p["detail_crop"], s / p["detail_texel"],
                              t / p["detail_texel"],
                              np.log2(np.maximum(footprint / p["detail_texel"], 1e-9)))
        detail = detail @ _GREY
        return color * (1 + p["detail_amount"] * 2 * (detail[:, None] - 0.5))


def _value_noise(coords: np.ndarray, seed: int) -> np.ndarray:
    """Trilinearly interpolated lattice noise in [0, 1]; lattice values from an integer hash."""
    cell = np.floor(coords)
    frac = coords - cell
    frac = frac * frac * (3 - 2 * frac)                        # smoothstep: C1 across cells
    cell = cell.astype(np.int64)
    value = np.zeros(len(coords))
    for corner in np.ndindex(2, 2, 2):
        w = np.where(np.array(corner, bool), frac, 1 - frac)
        weight = w[:, 0] * w[:, 1] * w[:, 2]
        value += weight * _hash01(cell + np.array(corner), seed)
    return value


def _hash01(lattice: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice points (M, 3) -> pseudo-random values in [0, 1) (a multiply-xorshift hash)."""
    lattice = lattice.astype(np.uint64)
    h = (lattice[:, 0] * np.uint64(73856093) + lattice[:, 1] * np.uint64(19349663)
         + lattice[:, 2] * np.uint64(83492791))
    h ^= np.uint64(seed * 2654435761 % 2 ** 32)
    h ^= h >> np.uint64(13)
    h *= np.uint64(0x5BD1E995)
    h ^= h >> np.uint64(15)
    return (h % np.uint64(1 << 24)).astype(np.float64) / float(1 << 24)


@dataclass
class Room:
    """The inside of the axis-aligned box [0, size]; surfaces 0..5 are the walls -x,+x,-y,+y,-z,+z."""

    size: np.ndarray
    textures: list[Texture]
    planar: bool = True

    def distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        # Exit distance from inside: per axis the wall the ray heads for, then the nearest.
        safe = np.where(np.abs(dirs) < _EPS, _EPS, dirs)
        wall = np.where(safe > 0, self.size, 0.0)
        return _min3((wall - origin) / safe)

    def surface_at(self, points: np.ndarray):
        gaps = np.concatenate([points.T, (self.size - points).T])       # (6, N) wall distances
        nearest = gaps.argmin(axis=0)
        axis, upper = nearest % 3, nearest // 3
        normal = np.zeros_like(points)
        normal[np.arange(len(points)), axis] = np.where(upper == 1, -1.0, 1.0)
        return normal, points, 2 * axis + upper, axis


@dataclass
class Box:
    """An oriented box: centre (3,), rotation (3, 3) box-to-world columns, half extents (3,)."""

    center: np.ndarray
    rotation: np.ndarray
    half: np.ndarray
    textures: list[Texture]
    planar: bool = True

    def distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        # Slab test in the box frame; only entries in front of the origin count.
        o = self.rotation.T @ (origin - self.center)
        d = dirs @ self.rotation
        d = np.where(np.abs(d) < _EPS, _EPS, d)
        t1, t2 = (-self.half - o) / d, (self.half - o) / d
        near = _max3(np.minimum(t1, t2))
        far = _min3(np.maximum(t1, t2))
        return np.where((far >= near) & (near > 1e-6), near, np.inf)

    def surface_at(self, points: np.ndarray):
        local = (points - self.center) @ self.rotation
        axis = _argmax3(np.abs(local) / self.half)
        normal_local = np.zeros_like(local)
        rows = np.arange(len(points))
        normal_local[rows, axis] = np.sign(local[rows, axis])
        return normal_local @ self.rotation.T, local, np.zeros(len(points), np.int64), axis

    def contains(self, point: np.ndarray, margin: float) -> bool:
        return bool((np.abs(self.rotation.T @ (point - self.center)) < self.half + margin).all())


@dataclass
class Sphere:
    """A sphere: centre (3,), radius; its texture coordinates are the point minus the centre."""

    center: np.ndarray
    radius: float
    textures: list[Texture]
    planar: bool = False

    def distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        # |o + t d - c|^2 = r^2, nearest root in front
        oc = origin - self.center
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = dirs @ oc
        disc = b * b - a * (oc @ oc - self.radius ** 2)
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        return np.where((disc > 0) & (t > 1e-6), t, np.inf)

    def surface_at(self, points: np.ndarray):
        local = points - self.center
        return (local / self.radius, local, np.zeros(len(points), np.int64),
                _argmax3(np.abs(local)))

    def contains(self, point: np.ndarray, margin: float) -> bool:
        return bool(np.linalg.norm(point - self.center) < self.radius + margin)


@dataclass
class Scene:
    """A room with objects in it and a light; ``render`` gives exact images, depth and normals.

    ``light`` is the unit direction towards a directional light; a non-empty ``lights`` (area
    lights, lighting.py) replaces it, with ``ambient`` their ambient term.
    """

    room: Room
    objects: list
    light: np.ndarray
    ambient: float = 0.4
    layout: str = "room"                  # "room" or "open" (photo.py)
    lights: list[AreaLight] = field(default_factory=list)

    @property
    def primitives(self) -> list:
        return [self.room, *self.objects]

    def depth(self, K: np.ndarray, P: np.ndarray, height: int, width: int) -> np.ndarray:
        """The (H, W) float64 z-depth of one view alone (no shading): a cheap visibility test."""
        return self._cast(K, P, height, width)[3].reshape(height, width)

    def _cast(self, K: np.ndarray, P: np.ndarray, height: int, width: int):
        """Camera origin, world rays with camera z = 1, nearest primitive and z-depth per pixel."""
        R, t = P[:3, :3], P[:3, 3]
        origin = -R.T @ t
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ np.linalg.inv(K).T
        dirs = rays @ R                       # R^T ray: camera-frame rays with z = 1, in world
        distances = np.stack([p.distance(origin, dirs) for p in self.primitives])
        winner = distances.argmin(axis=0)
        return origin, dirs, winner, distances[winner, np.arange(len(dirs))]

    def render(self, K: np.ndarray, P: np.ndarray, height: int, width: int) -> dict:
        """Ray cast one view through every pixel centre.

        Args:
            K: (3, 3) intrinsics. P: (4, 4) world-to-camera pose. height, width: image size.
        Returns:
            ``image`` (H, W, 3) uint8, ``depth`` (H, W) float32 z-depth, ``normal`` (3, H, W)
            float32 camera-frame unit normals facing the camera, ``labels`` (H, W) uint8 flags
            (1 planar, 2 textureless).
        """
        origin, dirs, winner, depth = self._cast(K, P, height, width)
        R = P[:3, :3]
        focal = np.sqrt(K[0, 0] * K[1, 1])

        albedo = np.zeros((len(dirs), 3))
        normal = np.zeros((len(dirs), 3))
        labels = np.zeros(len(dirs), np.uint8)
        for index, primitive in enumerate(self.primitives):
            hit = np.nonzero(winner == index)[0]
            if len(hit) == 0:
                continue
            points = origin + depth[hit, None] * dirs[hit]
            n, coords, surface, axis = primitive.surface_at(points)
            facing = np.einsum("ij,ij->i", n, dirs[hit])
            n = np.where(facing[:, None] > 0, -n, n)
            normal[hit] = n
            labels[hit] = 1 if primitive.planar else 0
            # A pixel spans about z / f metres across the ray, stretched by 1 / sqrt(cos) on a
            # slanted surface (the geometric mean of the two axes of its elliptic footprint).
            cosine = np.abs(facing) / np.linalg.norm(dirs[hit], axis=1)
            footprint = depth[hit] / focal / np.sqrt(np.maximum(cosine, 0.05))
            for s, texture in enumerate(primitive.textures):
                on = surface == s
                albedo[hit[on]] = texture.albedo(coords[on], axis[on], footprint[on])
                if texture.kind == "constant":
                    labels[hit[on]] |= 2
        if self.lights:
            # light adds in linear intensity; albedos (photographs) are sRGB-encoded
            shade = irradiance(self.lights, self.ambient, self.objects,
                               origin + depth[:, None] * dirs, normal)
            image = linear_to_srgb(np.clip(srgb_to_linear(np.clip(albedo, 0.0, 1.0))
                                           * shade[:, None], 0.0, 1.0))
        else:
            shade = self.ambient + (1 - self.ambient) * np.clip(normal @ self.light, 0.0, None)
            image = np.clip(albedo * shade[:, None], 0.0, 1.0)
        return {
            "image": np.round(image * 255).astype(np.uint8).reshape(height, width, 3),
            "depth": depth.reshape(height, width).astype(np.float32),
            "normal": (normal @ R.T).T.reshape(3, height, width).astype(np.float32),
            "labels": labels.reshape(height, width),
        }

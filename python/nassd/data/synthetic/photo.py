"""Photographic synthetic scenes: rooms and open scenes textured with photographs.

The geometry is analytic as in the solid style (scene.py: exact depth, normals and
poses); the surfaces carry crops of real photographs (textures.py), scaled, rotated and
colour-jittered, with a finer second photo multiplied in as high-frequency detail. Layouts:

- ``room``: a 4-10 m room with 3-9 boxes and spheres and 0-3 slanted panels (thin boxes);
- ``open``: a 20-40 m ground with far walls, 6-14 larger objects and 1-4 slanted panels.

Textureless surfaces (constant colour, label 2) and planar surfaces (label 1) stay labelled.
Cameras move along a path, looking at a common target, one step apart; the step is drawn per
scene log-uniformly, spanning the baselines of the DeMoN sets (SUN3D / RGB-D / Scenes11 / MVS:
a few centimetres to about a metre).
"""

from __future__ import annotations

import numpy as np

from nassd.data.synthetic.cameras import (free_space, look_at, random_intrinsics, random_rotation,
                                          yaw_rotation)
from nassd.data.synthetic.scene import Box, Room, Scene, Sphere, Texture
from nassd.data.synthetic.textures import PHOTOS, photo_pyramid

LAYOUTS = ("room", "open")
# Per layout: camera step between consecutive views (metres, log-uniform) and the size in
# metres that a photo's crop covers on a surface (log-uniform).
_STEP = {"room": (0.05, 0.4), "open": (0.15, 1.2)}
_SPAN = {"room": (0.6, 4.0), "open": (2.0, 12.0)}


def random_photo_texture(rng: np.random.Generator, span: tuple[float, float],
                         textureless: bool = False) -> Texture:
    """A random photographic texture whose photo crop covers ``span`` metres (log-uniform)."""
    if textureless:
        return Texture("constant", rng.uniform(0.25, 0.85, 3)[None])
    photo = PHOTOS[rng.integers(len(PHOTOS))]
    height, width = photo_pyramid(photo)[0].shape[:2]
    fraction = rng.uniform(0.3, 1.0)
    crop_w, crop_h = max(8, int(width * fraction)), max(8, int(height * fraction))
    crop = (int(rng.integers(width - crop_w + 1)), int(rng.integers(height - crop_h + 1)),
            crop_w, crop_h)
    size = float(np.exp(rng.uniform(*np.log(span))))
    texel = size / crop_w
    detail = PHOTOS[rng.integers(len(PHOTOS))]
    detail_h, detail_w = photo_pyramid(detail)[0].shape[:2]
    return Texture("photo", rng.uniform(0.75, 1.15, 3)[None], {  # colors[0]: per-channel gain
        "photo": photo, "crop": crop, "texel": texel,
        "angle": float(rng.uniform(0, 2 * np.pi)),
        "offset": rng.uniform(0, 2 * size, 2),
        "saturation": float(rng.uniform(0.4, 1.3)),
        "detail": detail, "detail_crop": (0, 0, detail_w, detail_h),
        "detail_texel": texel * float(rng.uniform(0.08, 0.3)),
        "detail_amount": float(rng.uniform(0.1, 0.35)),
    })


def random_photo_scene(rng: np.random.Generator, layout: str | None = None) -> Scene:
    """A random scene of one of :data:`LAYOUTS` (drawn when ``layout`` is None)."""
    if layout is None:
        layout = LAYOUTS[int(rng.random() < 0.35)]
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    span = _SPAN[layout]
    if layout == "room":
        size = np.array([rng.uniform(4, 10), rng.uniform(4, 10), rng.uniform(2.5, 4.0)])
        counts, panels, half_range = rng.integers(3, 10), rng.integers(0, 4), (0.15, 0.8)
    else:
        size = np.array([rng.uniform(20, 40), rng.uniform(20, 40), rng.uniform(10, 20)])
        counts, panels, half_range = rng.integers(6, 15), rng.integers(1, 5), (0.3, 2.0)
    plain_wall = rng.integers(6)
    walls = [random_photo_texture(rng, span, textureless=(i == plain_wall or rng.random() < 0.2))
             for i in range(6)]
    objects = []
    margin = half_range[1] + 0.5
    for _ in range(counts):
        textureless = rng.random() < 0.15
        if rng.random() < 0.8:
            half = rng.uniform(*half_range, 3)
            if rng.random() < 0.7:                                 # resting on the floor
                rotation, z = yaw_rotation(rng.uniform(0, 2 * np.pi)), half[2]
            else:                                                  # floating, tilted
                rotation = random_rotation(rng)
                z = rng.uniform(half_range[1] + 0.3, max(size[2] / 2, half_range[1] + 0.4))
            xy = rng.uniform(margin, size[:2] - margin)
            objects.append(Box(np.array([*xy, z]), rotation, half,
                               [random_photo_texture(rng, span, textureless)]))
        else:
            radius = rng.uniform(*half_range)
            center = np.array([*rng.uniform(margin, size[:2] - margin),
                               rng.uniform(radius, 2 * radius + 1.0)])
            objects.append(Sphere(center, radius, [random_photo_texture(rng, span)]))
    for _ in range(panels):                                        # slanted planes
        half = np.array([rng.uniform(0.4, 2.5 * half_range[1]),
                         rng.uniform(0.3, 2.0 * half_range[1]), rng.uniform(0.01, 0.04)])
        center = np.array([*rng.uniform(margin, size[:2] - margin),
                           rng.uniform(0.5, min(size[2] - 0.5, 3.0 * half_range[1] + 1.0))])
        objects.append(Box(center, random_rotation(rng), half,
                           [random_photo_texture(rng, span, rng.random() < 0.3)]))
    light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), 1.0])
    return Scene(Room(size, walls), objects, light / np.linalg.norm(light), layout=layout)


def random_path_views(scene: Scene, rng: np.random.Generator, K: np.ndarray, views: int,
                      height: int, width: int, step: float | None = None,
                      min_depth: float = 0.5, attempts: int = 200,
                      parallax: tuple[float, float] | None = None) -> list[dict]:
    """Render ``views`` views along a camera path, ``step`` metres apart, at a common target.

    The path runs mostly sideways to the gaze (as a hand-held or robot camera pans), with some
    forward and vertical motion; each view aims at the target give or take 0.2 m and rolls up to
    3 degrees. ``step`` None draws it per :data:`_STEP` of the scene's layout, or, with
    ``parallax`` (low, high), as a log-uniform fraction in that range of the first view's median
    depth (the baseline / depth ratio of real pairs, realism.py). A path is redrawn
    when a camera is not in free space or sees more than 2% of its pixels nearer than
    ``min_depth`` (checked on a depth map at 1/8 of the resolution before rendering).
    Returns the :meth:`Scene.render` dicts with the pose ``P`` (4, 4) added.
    """
    layout = scene.layout
    size = scene.room.size
    eye_height = (1.0, 2.0) if layout == "room" else (1.2, 4.0)
    reach = (1.5, 6.0) if layout == "room" else (5.0, 18.0)
    small = np.diag([1 / 8, 1 / 8, 1.0]) @ K
    for _ in range(attempts):
        if step is not None:
            spacing = step
        elif parallax is not None:
            ratio = float(np.exp(rng.uniform(*np.log(parallax))))
            spacing = 0.0                                          # set at view 0
        else:
            spacing = float(np.exp(rng.uniform(*np.log(_STEP[layout]))))
        start = np.array([*rng.uniform(0.5, size[:2] - 0.5), rng.uniform(*eye_height)])
        heading = rng.uniform(0, 2 * np.pi)
        distance = rng.uniform(*reach)
        target = start + distance * np.array([np.cos(heading), np.sin(heading), 0.0])
        target[2] = rng.uniform(0.3, 2.0)
        if not ((target > 0.3) & (target < size - 0.3)).all():
            continue
        gaze = (target - start) / np.linalg.norm(target - start)
        side = np.cross(gaze, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        motion = side + rng.normal(0, 0.3, 3) * [1, 1, 0.5]
        motion /= np.linalg.norm(motion)
        poses = []
        for view in range(views):
            center = start + view * spacing * motion
            if not free_space(scene, center, 0.3):
                break
            P = look_at(center, target + rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.05, 0.05))
            near = scene.depth(small, P, max(1, height // 8), max(1, width // 8))
            if (near < min_depth).mean() > 0.02:
                break
            if view == 0 and step is None and parallax is not None:
                spacing = ratio * float(np.median(near))
            poses.append(P)
        if len(poses) == views:
            return [{**scene.render(K, P, height, width), "P": P} for P in poses]
    raise RuntimeError(f"no valid camera path found in {attempts} attempts")


def render_sequence(seed: int, views: int = 10, height: int = 480, width: int = 640,
                    layout: str = "room", step: float = 0.15) -> dict:
    """One photographed scene seen by ``views`` cameras along a path: a test sequence for
    structure from motion and for multi-view depth.

    The cameras are ``step`` metres apart (in an ``open`` layout use about 0.5) and look at a
    common target, so every pair of views overlaps. Deterministic from ``seed``.

    Example::

        seq = render_sequence(0)                    # 10 views at 640x480
        Image.fromarray(seq["images"][0])           # the first frame
        seq["poses"][1] @ np.linalg.inv(seq["poses"][0])   # src_T_ref of views 0 -> 1

    Returns:
        ``images`` (V, H, W, 3) uint8, ``depths`` (V, H, W) float32 z-depth in metres,
        ``normals`` (V, 3, H, W) float32 camera-frame, ``labels`` (V, H, W) uint8 (1 planar,
        2 textureless), ``K`` (3, 3) pixels, ``poses`` (V, 4, 4) world-to-camera.
    """
    if views < 2:
        raise ValueError(f"views must be >= 2, got {views}")
    rng = np.random.default_rng(seed)
    scene = random_photo_scene(rng, layout)
    K = random_intrinsics(rng, height, width)
    frames = random_path_views(scene, rng, K, views, height, width, step=step)
    return {"images": np.stack([f["image"] for f in frames]),
            "depths": np.stack([f["depth"] for f in frames]),
            "normals": np.stack([f["normal"] for f in frames]),
            "labels": np.stack([f["labels"] for f in frames]),
            "K": K, "poses": np.stack([f["P"] for f in frames])}

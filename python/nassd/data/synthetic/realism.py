"""Options that bring the photographic scenes (photo.py) closer to real captures, each a switch.

- ``lights``: shading by 1-2 ceiling area lights (a large high one in the open layout), with
  inverse-square falloff, soft shadows and a little ambient light (lighting.py), instead of a
  directional light. Geometry-only: the same in every view of a scene.
- ``photometric``: per view, an exposure (auto-exposure to a brightness drawn per scene,
  jittered) and white-balance gains, shot and read noise, a mild defocus and motion blur, and
  JPEG frames at a random quality (photometric.py). The image alone changes; depth, normals and
  poses are exact.
- ``cameras``: a wider range of intrinsics (focal length 0.55-1.3 image widths, principal point
  up to 6% of the size off-centre) and camera steps set by the parallax: the step is a
  log-uniform 0.02-0.25 of the first view's median depth, the range of baseline / depth
  measured on the DeMoN samples (bench/RESULTS.md, "Synthetic data closer to real captures").
- ``furniture``: tables, shelves and stools of boxes, and thin poles (furniture.py).

The draws these add come from their own random streams of (seed, scene), so ``lights`` and
``photometric`` leave a scene's geometry, textures and cameras as they are without them
(``furniture`` adds objects, the others stay), and with every switch off a scene is the one the
photo style always gave.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from nassd.data.synthetic.lighting import AreaLight, light_power
from nassd.data.synthetic.scene import Scene

REALISM_PARTS = ("lights", "photometric", "cameras", "furniture")
PARALLAX = (0.02, 0.25)          # camera step / median depth of the first view, log-uniform
# the sub-streams of numpy.random.default_rng([seed, index, stream])
LIGHT_STREAM, CAMERA_STREAM, PHOTOMETRIC_STREAM, FURNITURE_STREAM = 1, 2, 3, 4


@dataclass(frozen=True)
class Realism:
    """Which of :data:`REALISM_PARTS` are on (module docstring); all off by default."""

    lights: bool = False
    photometric: bool = False
    cameras: bool = False
    furniture: bool = False

    @classmethod
    def parse(cls, text: str) -> "Realism":
        """``"all"``, ``"none"`` or a comma-separated list of :data:`REALISM_PARTS`."""
        if text == "all":
            return cls(*(True for _ in REALISM_PARTS))
        parts = [p.strip() for p in text.split(",") if p.strip()] if text != "none" else []
        unknown = [p for p in parts if p not in REALISM_PARTS]
        if unknown:
            raise ValueError(f"realism must be 'all', 'none' or a comma-separated list of "
                             f"{', '.join(REALISM_PARTS)}, got {text!r}")
        return cls(**{p: True for p in parts})

    def __bool__(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))

    def __str__(self) -> str:
        return ",".join(f.name for f in fields(self) if getattr(self, f.name)) or "none"


def random_lights(scene: Scene, rng: np.random.Generator) -> tuple[list[AreaLight], float]:
    """Area lights for ``scene`` and the ambient term: (lights, ambient).

    Room: 1-2 panels 0.3-1.2 m a side just under the ceiling; open: one 3-8 m panel 0.5 m under
    the top. A panel whose sample points lie inside an object is moved (up to 20 draws).
    """
    size = scene.room.size
    ambient = float(rng.uniform(0.08, 0.25))
    count, side, below = ((int(rng.integers(1, 3)), (0.3, 1.2), 0.02) if scene.layout == "room"
                          else (1, (3.0, 8.0), 0.5))
    lights = []
    for _ in range(count):
        for _ in range(20):
            light_side = float(rng.uniform(*side))
            center = np.array([*rng.uniform(light_side, size[:2] - light_side), size[2] - below])
            reach = center[2] * float(rng.uniform(0.7, 1.2)) / count ** 0.5
            light = AreaLight(center, light_side, light_power(reach, ambient))
            if not any(o.contains(y, 0.02) for y in light.samples() for o in scene.objects):
                lights.append(light)
                break
    return lights, ambient


def random_wide_intrinsics(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Pinhole K: focal length 0.55-1.3 widths (log-uniform; horizontal field of view about
    42-85 degrees), principal point up to 6% of the width / height off the centre."""
    f = width * float(np.exp(rng.uniform(np.log(0.55), np.log(1.3))))
    cx = (width - 1) / 2 + rng.uniform(-0.06, 0.06) * width
    cy = (height - 1) / 2 + rng.uniform(-0.06, 0.06) * height
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

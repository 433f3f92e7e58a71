"""Furniture-like solids and thin structures for the photographic scenes, built of boxes.

Room: 1-3 pieces, each a table (a top on four legs), a shelf (two sides, a back and 3-5 planks)
or a stool (a seat on four thin legs), turned about z, resting on the floor; 0-3 thin poles
(2-6 cm) floor to ceiling. Open layout: 2-6 posts (5-15 cm, 2-6 m high). Thin legs and poles
are the structures a matching network loses first: a few pixels wide, depth edges on both sides.
One texture per piece (a piece is one material), its photo crop covering 0.3-2 m (room) or
1-4 m (posts); every part is planar.
"""

from __future__ import annotations

import numpy as np

from nassd.data.synthetic.cameras import yaw_rotation
from nassd.data.synthetic.photo import random_photo_texture
from nassd.data.synthetic.scene import Box, Scene

PIECES = ("table", "shelf", "stool")
_SPAN = {"room": (0.3, 2.0), "open": (1.0, 4.0)}       # metres a texture's photo crop covers


def _part(origin: np.ndarray, rotation: np.ndarray, offset, half, texture) -> Box:
    """A box at ``offset`` (piece frame) from the piece's floor point ``origin``."""
    return Box(origin + rotation @ np.asarray(offset, float), rotation, np.asarray(half, float),
               [texture])


def _piece(kind: str, origin: np.ndarray, rotation: np.ndarray, rng: np.random.Generator,
           texture) -> list[Box]:
    if kind == "table":
        w, d, h = rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.5), rng.uniform(0.65, 0.8)
        leg = rng.uniform(0.02, 0.04)
        parts = [_part(origin, rotation, (0, 0, h - 0.02), (w, d, 0.02), texture)]
        parts += [_part(origin, rotation, (sx * (w - leg), sy * (d - leg), (h - 0.04) / 2),
                        (leg, leg, (h - 0.04) / 2), texture) for sx in (-1, 1) for sy in (-1, 1)]
        return parts
    if kind == "shelf":
        w, d, h = rng.uniform(0.3, 0.6), rng.uniform(0.15, 0.25), rng.uniform(0.8, 1.9)
        board = 0.015
        parts = [_part(origin, rotation, (sx * (w - board), 0, h / 2), (board, d, h / 2), texture)
                 for sx in (-1, 1)]
        parts.append(_part(origin, rotation, (0, d - board / 2, h / 2), (w, board / 2, h / 2),
                           texture))
        for z in np.linspace(0.05, h - board, int(rng.integers(3, 6))):
            parts.append(_part(origin, rotation, (0, 0, z), (w - 2 * board, d, board), texture))
        return parts
    h, r = rng.uniform(0.4, 0.7), rng.uniform(0.15, 0.25)                      # stool
    leg = rng.uniform(0.012, 0.02)
    parts = [_part(origin, rotation, (0, 0, h - 0.02), (r, r, 0.02), texture)]
    parts += [_part(origin, rotation, (sx * (r - leg), sy * (r - leg), (h - 0.04) / 2),
                    (leg, leg, (h - 0.04) / 2), texture) for sx in (-1, 1) for sy in (-1, 1)]
    return parts


def random_furniture(scene: Scene, rng: np.random.Generator) -> list[Box]:
    """The boxes to add to ``scene`` (module docstring), drawn from ``rng``."""
    size = scene.room.size
    span = _SPAN[scene.layout]
    boxes = []
    if scene.layout == "room":
        for _ in range(int(rng.integers(1, 4))):
            kind = PIECES[rng.integers(len(PIECES))]
            origin = np.array([*rng.uniform(1.0, size[:2] - 1.0), 0.0])
            boxes += _piece(kind, origin, yaw_rotation(rng.uniform(0, 2 * np.pi)), rng,
                            random_photo_texture(rng, span, rng.random() < 0.2))
        poles, thickness, height = int(rng.integers(0, 4)), (0.01, 0.03), (size[2], size[2])
    else:
        poles, thickness, height = int(rng.integers(2, 7)), (0.025, 0.075), (2.0, 6.0)
    for _ in range(poles):
        half = rng.uniform(*thickness)
        top = min(float(rng.uniform(*height)), size[2])
        center = np.array([*rng.uniform(0.5, size[:2] - 0.5), top / 2])
        boxes.append(Box(center, yaw_rotation(rng.uniform(0, np.pi / 2)),
                         np.array([half, half, top / 2]), [random_photo_texture(rng, span)]))
    return boxes

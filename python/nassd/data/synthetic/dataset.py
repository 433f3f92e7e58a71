"""Synthetic multi-view dataset: random rooms (scene.py) written in the DeMoN layout.

The embedded default data of the demo and the tests. Everything follows from ``seed``: scene k
draws from ``numpy.random.default_rng([seed, k])``, so a scene does not depend on how many
others are written.

Files written under ``out_dir`` (read back by demon.DemonDataset)::

    train.txt, test.txt                 scene names; the last ``test_fraction`` of the scenes
                                        are test scenes (a single scene is listed in both)
    scene_KKKKK/NNNN.png                lossless RGB frames (NNNN.jpg with realism photometric)
    scene_KKKKK/NNNN.npy                (H, W) float32 exact z-depth in metres (all valid)
    scene_KKKKK/NNNN_labels.npy         (H, W) uint8 flags: 1 planar surface, 2 textureless
    scene_KKKKK/cam.txt                 3x3 K shared by the views
    scene_KKKKK/poses.txt               per view a row-major 3x4 world-to-camera [R|t]
    new_normals/scene_KKKKK/NNNN_normal.npy   exact normals, NAS format (normal_files.py)
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from nassd.data.io import PathLike, write_rgb
from nassd.data.normal_files import nas_normal_path, write_nas_normal
from nassd.data.synthetic.cameras import (free_space, look_at, random_intrinsics, random_rotation,
                                          yaw_rotation)
from nassd.data.synthetic.furniture import random_furniture
from nassd.data.synthetic.photo import random_path_views, random_photo_scene
from nassd.data.synthetic.photometric import (BRIGHTNESS, auto_exposure, develop, encode_jpeg,
                                              random_photometry)
from nassd.data.synthetic.realism import (CAMERA_STREAM, FURNITURE_STREAM, LIGHT_STREAM,
                                          PARALLAX, PHOTOMETRIC_STREAM, Realism, random_lights,
                                          random_wide_intrinsics)
from nassd.data.synthetic.scene import Box, Room, Scene, Sphere, Texture

_TEXTURE_KINDS = ("sinusoids", "checker", "noise")


def random_texture(rng: np.random.Generator, textureless: bool = False) -> Texture:
    """A random solid texture; ``textureless`` gives a constant colour."""
    base = rng.uniform(0.25, 0.85, 3)
    if textureless:
        return Texture("constant", base[None])
    kind = _TEXTURE_KINDS[rng.integers(len(_TEXTURE_KINDS))]
    if kind == "sinusoids":
        waves = int(rng.integers(3, 6))
        directions = rng.normal(size=(waves, 3))
        return Texture(kind, np.concatenate([base[None], rng.uniform(-0.15, 0.15, (waves, 3))]), {
            "directions": directions / np.linalg.norm(directions, axis=1, keepdims=True),
            "frequencies": rng.uniform(0.7, 5.0, waves),        # cycles per metre
            "phases": rng.uniform(0, 2 * np.pi, waves),
            "amplitudes": rng.uniform(0.5, 1.0, waves),
        })
    other = np.clip(base + rng.uniform(-0.4, 0.4, 3), 0.05, 0.95)
    if kind == "checker":
        return Texture(kind, np.stack([base, other]), {"size": float(rng.uniform(0.25, 0.6))})
    return Texture(kind, np.stack([base, other]),
                   {"cell": float(rng.uniform(0.25, 0.6)), "seed": int(rng.integers(2 ** 30))})


def random_scene(rng: np.random.Generator) -> Scene:
    """A room (z up, floor at z = 0) of 2-5 boxes and 0-2 spheres; one wall always textureless."""
    size = np.array([rng.uniform(4, 8), rng.uniform(4, 8), rng.uniform(2.5, 3.5)])
    plain_wall = rng.integers(6)
    walls = [random_texture(rng, textureless=(i == plain_wall or rng.random() < 0.2))
             for i in range(6)]
    objects = []
    for _ in range(rng.integers(2, 6)):
        half = rng.uniform(0.15, 0.7, 3)
        if rng.random() < 0.7:                                     # resting on the floor
            rotation = yaw_rotation(rng.uniform(0, 2 * np.pi))
            z = half[2]
        else:                                                      # floating, tilted
            rotation = random_rotation(rng)
            z = rng.uniform(0.8, size[2] - 0.8)
        xy = rng.uniform(1.0, size[:2] - 1.0)
        objects.append(Box(np.array([*xy, z]), rotation, half,
                           [random_texture(rng, textureless=rng.random() < 0.25)]))
    for _ in range(rng.integers(0, 3)):
        radius = rng.uniform(0.2, 0.6)
        center = np.array([*rng.uniform(1.0, size[:2] - 1.0), rng.uniform(radius, 2.0)])
        objects.append(Sphere(center, radius, [random_texture(rng)]))
    light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
    return Scene(Room(size, walls), objects, light / np.linalg.norm(light))


def random_views(scene: Scene, rng: np.random.Generator, K: np.ndarray, views: int,
                 height: int, width: int, min_depth: float = 0.5, attempts: int = 100) -> list[dict]:
    """Render ``views`` views a small baseline apart (0.1-0.35 m) looking into the room.

    A rig is redrawn when a camera is not in free space, looks up or down too steeply, or sees
    more than 2% of its pixels nearer than ``min_depth``.
    Returns the :meth:`Scene.render` dicts with the pose ``P`` (4, 4) added.
    """
    for _ in range(attempts):
        start = np.array([*rng.uniform(0.5, scene.room.size[:2] - 0.5), rng.uniform(1.0, 2.0)])
        target = np.array([*rng.uniform(0.5, scene.room.size[:2] - 0.5), rng.uniform(0.5, 2.0)])
        gaze = target - start
        if np.linalg.norm(gaze) < 1.5 or abs(gaze[2]) > 0.8 * np.linalg.norm(gaze):
            continue
        rendered = []
        for view in range(views):
            offset = np.zeros(3)
            if view > 0:
                offset = rng.normal(size=3)
                offset *= rng.uniform(0.1, 0.35) / np.linalg.norm(offset)
            center = start + offset
            if not free_space(scene, center, 0.3):
                break
            P = look_at(center, target + rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.05, 0.05))
            frame = scene.render(K, P, height, width)
            if (frame["depth"] < min_depth).mean() > 0.02:
                break
            rendered.append({**frame, "P": P})
        if len(rendered) == views:
            return rendered
    raise RuntimeError(f"no valid camera rig found in {attempts} attempts")


TEXTURE_STYLES = ("solid", "photo")


def scene_frames(seed: int, index: int, views: int, height: int, width: int,
                 textures: str = "solid",
                 realism: Realism | None = None) -> tuple[np.ndarray, list[dict]]:
    """Scene ``index`` of the data set of ``seed``: its K (3, 3) and rendered views.

    ``textures`` "solid": rooms of solid textures, views 0.1-0.35 m around the first
    (:func:`random_scene`, :func:`random_views`); "photo": photographed rooms and open scenes,
    views along a camera path (photo.py). ``realism`` (photo only, realism.py): its switches;
    with ``photometric`` each view also carries its :class:`Photometry` as ``"photometry"``
    and ``image`` is the developed image (before JPEG). Depends only on (seed, index).
    """
    if textures not in TEXTURE_STYLES:
        raise ValueError(f"textures must be one of {', '.join(TEXTURE_STYLES)}, got {textures!r}")
    realism = realism or Realism()
    if realism and textures != "photo":
        raise ValueError(f"realism ({realism}) needs textures='photo', got {textures!r}")
    rng = np.random.default_rng([seed, index])
    if textures == "solid":
        scene = random_scene(rng)
        K = random_intrinsics(rng, height, width)
        return K, random_views(scene, rng, K, views, height, width)
    scene = random_photo_scene(rng)
    K = random_intrinsics(rng, height, width)
    if realism.furniture:
        scene.objects += random_furniture(scene,
                                          np.random.default_rng([seed, index, FURNITURE_STREAM]))
    if realism.lights:
        scene.lights, scene.ambient = random_lights(
            scene, np.random.default_rng([seed, index, LIGHT_STREAM]))
    if realism.cameras:
        K = random_wide_intrinsics(np.random.default_rng([seed, index, CAMERA_STREAM]),
                                   height, width)
    frames = random_path_views(scene, rng, K, views, height, width,
                               parallax=PARALLAX if realism.cameras else None)
    if realism.photometric:
        scene_rng = np.random.default_rng([seed, index, PHOTOMETRIC_STREAM])
        brightness = float(np.exp(scene_rng.uniform(*np.log(BRIGHTNESS))))
        for view, frame in enumerate(frames):
            view_rng = np.random.default_rng([seed, index, PHOTOMETRIC_STREAM, view])
            jittered = random_photometry(view_rng, width)
            frame["photometry"] = dataclasses.replace(
                jittered, exposure=jittered.exposure * auto_exposure(frame["image"], brightness))
            frame["image"] = develop(frame["image"], frame["photometry"], view_rng)
    return K, frames


def _write_scene(out_dir: Path, index: int, seed: int, views: int, height: int, width: int,
                 textures: str, realism: Realism) -> str:
    K, frames = scene_frames(seed, index, views, height, width, textures, realism)
    name = f"scene_{index:05d}"
    scene_dir = out_dir / name
    scene_dir.mkdir(exist_ok=True)
    for i, frame in enumerate(frames):
        stem = f"{i:04d}"
        quality = frame["photometry"].jpeg_quality if "photometry" in frame else None
        if quality is None:
            write_rgb(scene_dir / f"{stem}.png", frame["image"])
        else:
            (scene_dir / f"{stem}.jpg").write_bytes(encode_jpeg(frame["image"], quality))
        np.save(scene_dir / f"{stem}.npy", frame["depth"])
        np.save(scene_dir / f"{stem}_labels.npy", frame["labels"])
        write_nas_normal(nas_normal_path(scene_dir, stem), torch.from_numpy(frame["normal"]))
    np.savetxt(scene_dir / "cam.txt", K)
    np.savetxt(scene_dir / "poses.txt", np.stack([f["P"][:3].ravel() for f in frames]))
    return name


def write_scenes(out_dir: Path, indices, views: int, height: int, width: int, seed: int,
                 textures: str, workers: int, realism: Realism) -> list[str]:
    """Render scenes ``indices`` of ``seed`` into ``out_dir`` (created); their folder names.
    Scene k depends only on (seed, k), so any subset gives the files of the whole set."""
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(out_dir, k, seed, views, height, width, textures, realism) for k in indices]
    if workers == 1:
        return [_write_scene(*job) for job in jobs]
    # spawn: a forked copy of a process holding torch's thread pools can deadlock
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=context) as pool:
        return list(pool.map(_write_scene, *zip(*jobs)))


def write_synthetic_dataset(out_dir: PathLike, num_scenes: int, views_per_scene: int = 3,
                            height: int = 480, width: int = 640, seed: int = 0,
                            test_fraction: float = 0.2, textures: str = "solid",
                            workers: int = 1, realism: Realism | None = None) -> list[Path]:
    """Write ``num_scenes`` random scenes of ``views_per_scene`` views in the layout above.

    ``textures``: "solid" or "photo" (:func:`scene_frames`; "photo" needs scikit-image's data
    images, textures.py). ``realism``: the switches of realism.py (photo only; default all off).
    ``workers`` > 1 renders scenes in that many processes; the files do not depend on it.

    Returns:
        The scene folders written, in order.
    """
    if num_scenes < 1 or views_per_scene < 2:
        raise ValueError(f"need num_scenes >= 1 and views_per_scene >= 2, "
                         f"got {num_scenes} and {views_per_scene}")
    if textures not in TEXTURE_STYLES:
        raise ValueError(f"textures must be one of {', '.join(TEXTURE_STYLES)}, got {textures!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    realism = realism or Realism()
    if realism and textures != "photo":
        raise ValueError(f"realism ({realism}) needs textures='photo', got {textures!r}")
    out_dir = Path(out_dir)
    names = write_scenes(out_dir, range(num_scenes), views_per_scene, height, width, seed,
                         textures, workers, realism)
    tests = min(max(1, round(num_scenes * test_fraction)), num_scenes - 1) if num_scenes > 1 else 1
    train = names[:num_scenes - tests] if num_scenes > 1 else names
    (out_dir / "train.txt").write_text("".join(f"{n}\n" for n in train))
    (out_dir / "test.txt").write_text("".join(f"{n}\n" for n in names[len(names) - tests:]))
    return [out_dir / n for n in names]

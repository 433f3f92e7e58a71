"""COLMAP models: structure-from-motion with pycolmap, reading, undistortion, and conversion.

COLMAP stores for every registered image the world-to-camera pose ``X_cam = R(qvec) X + tvec``
(``qvec`` = w, x, y, z; the same OpenCV camera axes as this package) and its camera's
intrinsics with pixel centres at +0.5 (its image origin is the top-left corner of the top-left
pixel). :func:`world_to_camera` and :func:`colmap_intrinsics` convert both into DESIGN.md §2's
conventions; ``src_T_ref = P_src P_ref^-1`` (:func:`nassd.data.geometry.relative_pose`) then
gives the poses the networks take, as for DeMoN files.

A model is read as text or binary (``cameras``, ``images``, ``points3D`` files, with or without
COLMAP 3.12's ``rigs``/``frames``). Only pinhole cameras are used directly: a model with lens
distortion is undistorted first (:func:`undistort_model`).
"""

from __future__ import annotations

import math
import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError
from tqdm import tqdm

from nassd.data.geometry import pixel_grid, relative_pose
from nassd.data.io import PathLike
from nassd.data.paths import path_under
from nassd.data.sample import load_image

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")
# Up to this many images every pair is matched; beyond, each image with its neighbours in
# file order (a video or a walk-around), which grows linearly instead of quadratically.
EXHAUSTIVE_MATCHING_MAX_IMAGES = 50


@dataclass
class ColmapViews:
    """The registered images of a COLMAP model, in image-name order, in this package's conventions.

    Attributes:
        names: image names (paths relative to ``image_dir``).
        image_dir: the folder the names are relative to.
        K: (N, 3, 3) intrinsics at the image resolution, integer pixel centres (DESIGN §2).
        sizes: (N, 2) image (height, width).
        poses: (N, 4, 4) world-to-camera ``P``.
        points: (M, 3) sparse scene points in world coordinates.
        visibility: per image, the indices into ``points`` of the points it observes.
    """

    names: list[str]
    image_dir: Path
    K: np.ndarray
    sizes: np.ndarray
    poses: np.ndarray
    points: np.ndarray
    visibility: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.names)

    @property
    def image_paths(self) -> list[Path]:
        return [self.image_dir / name for name in self.names]

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) camera centres ``-R^T t`` in world coordinates."""
        R, t = self.poses[:, :3, :3], self.poses[:, :3, 3]
        return -np.einsum("nji,nj->ni", R, t)

    def point_depths(self, index: int) -> np.ndarray:
        """z-depths in view ``index`` of the sparse points it observes."""
        seen = self.points[self.visibility[index]]
        P = self.poses[index]
        return seen @ P[2, :3] + P[2, 3]


def world_to_camera(qvec, tvec) -> np.ndarray:
    """The (4, 4) world-to-camera ``P = [R | t]`` of a COLMAP pose.

    Args:
        qvec: (4,) unit quaternion (w, x, y, z) of ``R`` (normalised here).
        tvec: (3,) translation ``t``: ``X_cam = R X_world + t``.
    """
    w, x, y, z = np.asarray(qvec, dtype=np.float64) / np.linalg.norm(qvec)
    P = np.eye(4)
    P[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    P[:3, 3] = np.asarray(tvec, dtype=np.float64)
    return P


def colmap_intrinsics(model_name: str, params) -> np.ndarray:
    """(3, 3) ``K`` with integer pixel centres from a COLMAP pinhole camera.

    ``PINHOLE`` params are (fx, fy, cx, cy), ``SIMPLE_PINHOLE`` (f, cx, cy). COLMAP puts the
    centre of the top-left pixel at (0.5, 0.5), this package at (0, 0): ``c = c_colmap - 0.5``.
    """
    params = [float(p) for p in params]
    if model_name == "PINHOLE":
        fx, fy, cx, cy = params
    elif model_name == "SIMPLE_PINHOLE":
        fx, cx, cy = params
        fy = fx
    else:
        raise ValueError(f"camera model {model_name} has lens distortion: undistort the model "
                         f"first (undistort_model); usable directly: {', '.join(PINHOLE_MODELS)}")
    return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


def _require_pycolmap():
    try:
        import pycolmap
    except ImportError as error:  # a dependency, but say what to do if it is missing
        raise ImportError("reading COLMAP models and running SfM need pycolmap: "
                          "pip install pycolmap") from error
    return pycolmap


def _load_reconstruction(model_dir: PathLike):
    pycolmap = _require_pycolmap()
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise FileNotFoundError(f"no such COLMAP model folder: {model_dir}")
    try:
        return pycolmap.Reconstruction(model_dir)
    except (ValueError, RuntimeError) as error:
        raise ValueError(f"{model_dir}: not a COLMAP model (cameras, images and points3D as "
                         f".txt or .bin): {str(error).splitlines()[0]}") from error


def is_pinhole_model(model_dir: PathLike) -> bool:
    """True when every camera of the model is PINHOLE or SIMPLE_PINHOLE."""
    reconstruction = _load_reconstruction(model_dir)
    return all(c.model_name in PINHOLE_MODELS for c in reconstruction.cameras.values())


def read_colmap_model(model_dir: PathLike, image_dir: PathLike) -> ColmapViews:
    """The registered images of a pinhole COLMAP model whose image names live in ``image_dir``.

    Raises ``ValueError`` for a model with fewer than 2 registered images, with no 3D points,
    with distorted cameras or with an image name that leaves ``image_dir`` (paths.py), and
    ``FileNotFoundError`` when images named by the model are missing.
    """
    reconstruction = _load_reconstruction(model_dir)
    image_dir = Path(image_dir)
    images = sorted((im for im in reconstruction.images.values() if im.has_pose),
                    key=lambda im: im.name)
    if len(images) < 2:
        raise ValueError(f"{model_dir}: {len(images)} registered image(s); depth from multiple "
                         "views needs at least 2 (photos that overlap more, with texture)")
    if reconstruction.num_points3D() == 0:
        raise ValueError(f"{model_dir}: the model has no 3D points, which set each view's depth "
                         "range and source views; export the model with its points3D "
                         "(or triangulate it in COLMAP)")
    for image in images:           # names come from the model file: they stay in image_dir
        path_under(image_dir, image.name, f"{model_dir}: image {image.image_id}")
    missing = [im.name for im in images if not (image_dir / im.name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} of the model's {len(images)} images are not in {image_dir} "
            f"(e.g. {', '.join(missing[:3])}): pass the image folder the model was made from")
    point_ids = sorted(reconstruction.point3D_ids())
    row = {pid: i for i, pid in enumerate(point_ids)}
    points = np.array([reconstruction.points3D[pid].xyz for pid in point_ids], np.float64)
    K, sizes, poses, visibility = [], [], [], []
    for image in images:
        camera = reconstruction.cameras[image.camera_id]
        K.append(colmap_intrinsics(camera.model_name, camera.params))
        sizes.append((camera.height, camera.width))
        rotation = image.cam_from_world().rotation.quat          # x, y, z, w
        poses.append(world_to_camera(np.roll(rotation, 1), image.cam_from_world().translation))
        seen = {row[p.point3D_id] for p in image.points2D if p.has_point3D()}
        visibility.append(np.array(sorted(seen), np.int64))
    return ColmapViews([im.name for im in images], image_dir, np.stack(K),
                       np.array(sizes, np.int64), np.stack(poses), points, visibility)


def undistort_model(model_dir: PathLike, image_dir: PathLike, out_dir: PathLike,
                    verbose: bool = False) -> tuple[Path, Path]:
    """Undistort a model's images and cameras to pinhole ones with pycolmap (its log shown only
    when ``verbose``).

    Writes ``out_dir/images`` and ``out_dir/sparse``; returns (model folder, image folder).
    """
    pycolmap = _require_pycolmap()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _load_reconstruction(model_dir)                      # a clear error for a bad folder
    with _pycolmap_log(pycolmap, verbose):
        pycolmap.undistort_images(out_dir, Path(model_dir), Path(image_dir),
                                  output_type="COLMAP")
    return out_dir / "sparse", out_dir / "images"


def list_images(image_dir: PathLike) -> list[str]:
    """Names of the JPEG and PNG files directly in ``image_dir``, sorted."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"no such image folder: {image_dir}")
    return sorted(p.name for p in image_dir.iterdir()
                  if p.is_file() and p.suffix in IMAGE_SUFFIXES)


def read_image_sizes(image_dir: PathLike) -> tuple[dict[str, tuple[int, int]], dict[str, str]]:
    """The (height, width) of every readable photo of :func:`list_images`, and for every file
    that is no readable image, why (a text file named ``.jpg``, a truncated PNG, ...)."""
    image_dir = Path(image_dir)
    sizes, unreadable = {}, {}
    for name in list_images(image_dir):
        try:
            with Image.open(image_dir / name) as image:
                width, height = image.size
                image.verify()          # reads the file through: a PNG's chunks and their CRCs
        except UnidentifiedImageError:
            unreadable[name] = "not an image format PIL knows"
        except (OSError, SyntaxError, ValueError) as error:
            unreadable[name] = str(error) or type(error).__name__
        else:
            sizes[name] = (height, width)
    return sizes, unreadable


@contextmanager
def _pycolmap_log(pycolmap, verbose: bool):
    """pycolmap logs every step through glog (over a hundred lines for four photos): only its
    errors unless ``verbose``."""
    level = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = max(level, int(pycolmap.logging.ERROR))
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def _database_cameras(pycolmap, database: Path) -> dict[str, int]:
    """The camera id of every image in the database, by image name."""
    db = pycolmap.Database.open(database)
    try:
        return {image.name: image.camera_id for image in db.read_all_images()}
    finally:
        db.close()


def _extract_features(pycolmap, database: Path, image_dir: Path,
                      sizes: dict[str, tuple[int, int]], camera_model: str, options,
                      chunk: int, bar) -> None:
    """SIFT features of every image into ``database``, one camera per image size.

    COLMAP's reader gives the images of one call one camera (CameraMode.SINGLE) and skips
    those of another size (CAMERA_SINGLE_DIM_ERROR), so each size is extracted on its own, in
    calls of ``chunk`` images (COLMAP extracts the images of a call in parallel, one a thread);
    the calls after a size's first name the camera that one made.
    """
    groups: dict[tuple[int, int], list[str]] = {}
    for name in sorted(sizes):
        groups.setdefault(sizes[name], []).append(name)
    for names in groups.values():
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        for first in range(0, len(names), chunk):
            part = names[first:first + chunk]
            pycolmap.extract_features(database, image_dir, image_names=part,
                                      camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=options,
                                      device=pycolmap.Device.cpu)
            if reader.existing_camera_id < 0:
                cameras = _database_cameras(pycolmap, database)
                reader.existing_camera_id = next((cameras[n] for n in part if n in cameras), -1)
            bar.update(len(part))


def run_sfm(image_dir: PathLike, out_dir: PathLike, camera_model: str = "SIMPLE_RADIAL",
            matcher: str = "auto", max_image_size: int = 1600, seed: int = 0,
            threads: int = -1, verbose: bool = False, progress: bool = True) -> Path:
    """Structure from motion on the CPU: SIFT features, matching, incremental mapping.

    The images of one size share one camera (``camera_model``, its parameters estimated);
    photos of several sizes (several cameras, or resized copies) get one camera per size.
    Files that are no readable image (:func:`read_image_sizes`) are left out. ``matcher`` is
    ``"exhaustive"``, ``"sequential"`` or ``"auto"`` (exhaustive up to
    :data:`EXHAUSTIVE_MATCHING_MAX_IMAGES` images). pycolmap's log is shown only when
    ``verbose``; ``progress`` shows a bar for feature extraction and mapping and a line for
    matching. Writes ``out_dir/database.db`` and the models to ``out_dir/sparse/<k>``; returns
    the folder of the model with the most registered images. Raises ``ValueError`` when fewer
    than 2 images register.
    """
    pycolmap = _require_pycolmap()
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    sizes, _ = read_image_sizes(image_dir)
    names = sorted(sizes)
    if len(names) < 2:
        raise ValueError(f"{image_dir}: {len(names)} readable image(s); SfM needs at least 2 "
                         "overlapping photos (JPEG or PNG)")
    if matcher not in ("auto", "exhaustive", "sequential"):
        raise ValueError(f"matcher must be auto, exhaustive or sequential, got {matcher!r}")
    if matcher == "auto":
        matcher = "exhaustive" if len(names) <= EXHAUSTIVE_MATCHING_MAX_IMAGES else "sequential"
    out_dir.mkdir(parents=True, exist_ok=True)
    database = out_dir / "database.db"
    database.unlink(missing_ok=True)                     # a stale database would mix runs
    pycolmap.set_random_seed(seed)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.num_threads = threads
    chunk = threads if threads > 0 else os.cpu_count() or 1
    with _pycolmap_log(pycolmap, verbose):
        with tqdm(total=len(names), desc="sfm features", unit="image",
                  disable=not progress) as bar:
            _extract_features(pycolmap, database, image_dir, sizes, camera_model, extraction,
                              chunk, bar)
        if progress:
            print(f"sfm matching: {len(names)} images, {matcher}", flush=True)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = threads
        match = pycolmap.match_exhaustive if matcher == "exhaustive" else pycolmap.match_sequential
        match(database, matching_options=matching, device=pycolmap.Device.cpu)
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = threads
        options.random_seed = seed
        options.min_model_size = 2
        sparse = out_dir / "sparse"
        sparse.mkdir(exist_ok=True)
        # The bar counts the images of the model being built: a new model starts from a pair.
        with tqdm(total=len(names), desc="sfm mapping", unit="image",
                  disable=not progress) as bar:
            models = pycolmap.incremental_mapping(
                database, image_dir, sparse, options,
                initial_image_pair_callback=lambda: (bar.reset(), bar.update(2)),
                next_image_callback=lambda: bar.update(1))
    registered = {k: m.num_reg_images() for k, m in models.items()}
    if not registered or max(registered.values()) < 2:
        raise ValueError(f"SfM registered {max(registered.values(), default=0)} of "
                         f"{len(names)} images of {image_dir}: photograph the scene with more "
                         "overlap (about 70% between neighbours) and more texture, or pass a "
                         "COLMAP model with --colmap")
    return sparse / str(max(registered, key=registered.get))


def depth_range(views: ColmapViews, index: int, percentiles=(1.0, 99.0)) -> tuple[float, float]:
    """Robust (near, far) depth of view ``index`` from the sparse points in front of it."""
    depths = views.point_depths(index)
    depths = depths[depths > 0]
    if len(depths) == 0:
        raise ValueError(f"{views.names[index]}: no sparse point in front of the camera; "
                         "its depth range is unknown")
    near, far = np.percentile(depths, percentiles)
    return float(near), float(far)


def scene_depth_range(views: ColmapViews, percentiles=(1.0, 99.0)) -> tuple[float, float]:
    """Robust (near, far) depth over every view: the percentiles of the depths of all views'
    sparse points in front of them, pooled (one colour scale for every view's depth map)."""
    depths = np.concatenate([views.point_depths(i) for i in range(len(views))])
    depths = depths[depths > 0]
    if len(depths) == 0:
        raise ValueError("no sparse point in front of any camera; the depth range is unknown")
    near, far = np.percentile(depths, percentiles)
    return float(near), float(max(far, near * 1.001))


def resample_to_intrinsics(image: torch.Tensor, K_from: torch.Tensor, K_to: torch.Tensor,
                           size: tuple[int, int]) -> torch.Tensor:
    """The image a camera at the same pose with intrinsics ``K_to`` would see, of ``size`` (H, W).

    A change of pinhole intrinsics alone is the homography ``K_from K_to^-1`` between pixels,
    so sources taken with another camera line up with a reference's ``K``.

    Args:
        image: (3, H0, W0) with intrinsics ``K_from`` (3, 3); ``K_to`` (3, 3) at ``size``.
    """
    h0, w0 = image.shape[-2:]
    if (h0, w0) == tuple(size) and torch.equal(K_from, K_to):
        return image                                     # the same camera: nothing to do
    height, width = size
    pixels = pixel_grid(height, width, torch.float64).reshape(3, -1)
    source = K_from.double() @ torch.linalg.solve(K_to.double(), pixels)
    # align_corners=True: -1 and 1 are the centres of the first and last pixels (DESIGN §2).
    grid = torch.stack([source[0] / source[2] / max(w0 - 1, 1) * 2 - 1,
                        source[1] / source[2] / max(h0 - 1, 1) * 2 - 1], -1)
    warped = F.grid_sample(image[None].double(), grid.reshape(1, height, width, 2),
                           mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped[0].to(image.dtype)


def fit_size(height: int, width: int, max_side: int, multiple: int = 4) -> tuple[int, int]:
    """An input size of the image's aspect ratio: longest side at most ``max_side``, both sides
    rounded down to ``multiple`` (the networks need multiples of 4)."""
    scale = min(1.0, max_side / max(height, width))
    return (max(multiple, math.floor(height * scale) // multiple * multiple),
            max(multiple, math.floor(width * scale) // multiple * multiple))


def load_views(views: ColmapViews, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Every view's image at the network input ``size`` (H, W) and its intrinsics there.

    Returns (N, 3, H, W) float32 images in [0, 1] (antialiased resizing) and (N, 3, 3) K.
    """
    from nassd.data.datasets import resize_sample  # the pipeline's resizing (K follows)

    images, K = [], []
    for path, K_view in zip(views.image_paths, views.K):
        image = load_image(path)
        resized = resize_sample({"ref_image": image, "src_images": image[None][:0],
                                 "K": torch.from_numpy(K_view).float()}, size)
        images.append(resized["ref_image"])
        K.append(resized["K"])
    return torch.stack(images), torch.stack(K)


def view_sample(views: ColmapViews, images: torch.Tensor, K: torch.Tensor, ref: int,
                sources: list[int], mindepth: float,
                percentiles=(1.0, 99.0)) -> tuple[dict, float]:
    """The network input of view ``ref`` with its ``sources``, and the scene's scale in it.

    SfM's scale is arbitrary and the network sweeps the fixed range ``[mindepth, D mindepth]``,
    so the scene is scaled per view: its near depth (the low percentile of the view's sparse
    points' depths, less 10%) is moved to ``mindepth`` by multiplying the translations by
    ``scale = mindepth / near``; the planes then lie at ``near D / k`` in SfM units, uniform in
    inverse depth, and a predicted depth is ``depth / scale`` in SfM units. Sources seen by other
    cameras are resampled to the reference's intrinsics (:func:`resample_to_intrinsics`).

    Args:
        images, K: the output of :func:`load_views`.
    Returns:
        (sample dict of sample.py without ground truth, scale).
    """
    near, _ = depth_range(views, ref, percentiles)
    scale = mindepth / (0.9 * near)
    size = tuple(images.shape[-2:])
    src_T_ref = torch.from_numpy(np.stack([relative_pose(views.poses[s], views.poses[ref])
                                           for s in sources])).float()
    src_T_ref[:, :3, 3] *= scale
    src_images = torch.stack([resample_to_intrinsics(images[s], K[s], K[ref], size)
                              for s in sources])
    return {"ref_image": images[ref], "src_images": src_images, "K": K[ref],
            "src_T_ref": src_T_ref}, scale

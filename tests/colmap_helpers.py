"""Test helper: COLMAP models written by pycolmap from known cameras, poses and points."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap


def write_colmap_model(out_dir: Path, K: np.ndarray, size: tuple[int, int], poses: np.ndarray,
                       points: np.ndarray, names: list[str], text: bool = True,
                       camera_model: str = "PINHOLE", extra_params=()) -> Path:
    """A model of one camera (our ``K``, integer pixel centres, converted to COLMAP's +0.5),
    images with world-to-camera ``poses`` (N, 4, 4), and the ``points`` (M, 3) that project
    in front of a camera and inside its image, each observed there.

    ``camera_model`` PINHOLE takes (fx, fy, cx, cy); SIMPLE_PINHOLE and SIMPLE_RADIAL use fx
    (and ``extra_params``).
    """
    height, width = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_PINHOLE": [fx, cx, cy]}.get(
        camera_model, [fx, cx, cy, *extra_params])
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, camera_model, float(fx), width, height)
    camera.params = np.array(params, np.float64)
    reconstruction.add_camera_with_trivial_rig(camera)
    tracks = [pycolmap.Track() for _ in points]
    for i, (P, name) in enumerate(zip(poses, names)):
        cam = points @ P[:3, :3].T + P[:3, 3]
        uv = cam[:, :2] / cam[:, 2:] * [fx, fy] + [cx, cy]
        seen = np.nonzero((cam[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < width)
                          & (uv[:, 1] > 0) & (uv[:, 1] < height))[0]
        image = pycolmap.Image(name=name, keypoints=uv[seen], camera_id=1, image_id=i + 1)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(P[:3]))
        for k, j in enumerate(seen):
            tracks[j].add_element(i + 1, k)
    for point, track in zip(points, tracks):
        if track.length() > 0:
            reconstruction.add_point3D(point, track, np.array([128, 128, 128], np.uint8))
    out_dir.mkdir(parents=True, exist_ok=True)
    (reconstruction.write_text if text else reconstruction.write_binary)(out_dir)
    return out_dir

"""Time ``nassd reconstruct`` per stage on a rendered photographic sequence, and picture the
fusion of its ground-truth depth maps.

    python bench/reconstruct_sequence.py OUT_DIR [--views 10 --height 480 --width 640]
        [--checkpoint CKPT] [-- extra nassd reconstruct options]

Writes ``OUT_DIR/images/`` (the sequence), runs ``nassd reconstruct OUT_DIR/images
OUT_DIR/run`` (SfM included) and prints its ``timings.json``; without ``--checkpoint`` the model
is the default architecture, untrained (the timings do not depend on the weights). Also writes
``OUT_DIR/ground_truth_preview.png``: the fusion stage on the true depth maps, normals and poses,
and ``OUT_DIR/scores.json``: the fused cloud against that true one, once SfM's frame is mapped
onto the true frame by the similarity that best aligns the cameras (precision, recall and
F-score at 2, 5 and 10 cm; ``nassd.evaluation.cloud_metrics``). With ``-- --colmap-workspace``
(and ``--mesh``), COLMAP's fusion of the same maps (``run/dense/fused.ply``) and the Poisson
mesh's vertices are scored the same way, under ``colmap_fusion`` and ``mesh``; so is COLMAP's
fusion with nassd's thresholds (``colmap_fusion_nassd_thresholds``), and the maps of the
workspace are scored view by view against the true maps seen through SfM's cameras
(``workspace_maps``, ``nassd.mvs.colmap_scores``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nassd.training.checkpoint import save_checkpoint
from nassd.cli import main
from nassd.data.geometry import pixel_grid
from nassd.evaluation.cloud_metrics import align_cameras, camera_centers, cloud_scores
from nassd.mvs.colmap import ColmapViews, read_colmap_model
from nassd.mvs.colmap_scores import score_workspace_maps
from nassd.mvs.colmap_workspace import stereo_fusion
from nassd.pictures.cloud_preview import render_cloud_preview
from nassd.training.config import config_from_dict
from nassd.data.io import write_rgb
from nassd.data.synthetic.photo import render_sequence
from nassd.mvs.fusion import fuse_depth_maps
from nassd.models import NASModel
from nassd.data.ply import read_mesh_ply, read_ply

TAUS = (0.02, 0.05, 0.10)   # metres; the sequence's cameras are 0.15 m apart, 1-6 m from walls
# COLMAP's fusion with the agreement nassd's fusion asks by default: reprojection < 1 px, depth
# within 1%, no normal test, the pixel and at least 2 others.
NASSD_THRESHOLDS = {"max_reprojection": 1.0, "max_relative_depth": 0.01,
                    "max_normal_error": 180.0, "min_pixels": 3}


def untrained_checkpoint(path: Path) -> Path:
    config = config_from_dict({})
    torch.manual_seed(0)
    model = NASModel.build(**config.model.build_kwargs())
    return save_checkpoint({"step": 0, "config": config.to_dict(), "model": model.state_dict()},
                           path)


def score_reconstruction(run_dir: Path, image_dir: Path, sequence: dict,
                         truth_points: np.ndarray) -> dict:
    """The fused cloud of ``run_dir`` in the true frame, scored against ``truth_points``; and
    COLMAP's fused cloud and the mesh's vertices where the run wrote them."""
    if (run_dir / "undistorted" / "sparse").is_dir():     # the model reconstruct used
        views = read_colmap_model(run_dir / "undistorted" / "sparse",
                                  run_dir / "undistorted" / "images")
    else:
        views = max((read_colmap_model(d, image_dir) for d in (run_dir / "sparse").iterdir()),
                    key=len)
    true_poses = sequence["poses"][[int(Path(name).stem) for name in views.names]]
    s, R, t = align_cameras(views.poses, true_poses)
    residual = np.linalg.norm(s * views.centers @ R.T + t - camera_centers(true_poses), axis=1)

    def scores(vertex: dict) -> dict:
        points = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float64)
        return cloud_scores(s * points @ R.T + t, truth_points, TAUS)

    out = {"registered": len(views), "sfm_scale": s,
           "camera_alignment_rms": float(np.sqrt((residual ** 2).mean())),
           "true_points": int(len(truth_points)), **scores(read_ply(run_dir / "fused.ply"))}
    if (run_dir / "dense" / "fused.ply").is_file():
        out["colmap_fusion"] = scores(read_ply(run_dir / "dense" / "fused.ply"))
        start = time.perf_counter()
        stereo_fusion(run_dir / "dense", run_dir / "dense" / "fused-nassd-thresholds.ply",
                      **NASSD_THRESHOLDS)
        out["colmap_fusion_nassd_thresholds"] = {
            "options": NASSD_THRESHOLDS, "seconds": round(time.perf_counter() - start, 2),
            **scores(read_ply(run_dir / "dense" / "fused-nassd-thresholds.ply"))}
        maps = score_workspace_maps(run_dir / "dense", true_samples(views, sequence),
                                    (1e-3, float("inf")), scale=s)
        out["workspace_maps"] = maps["summary"]["all"]
    if (run_dir / "meshed-poisson.ply").is_file():
        vertex, faces = read_mesh_ply(run_dir / "meshed-poisson.ply")
        out["mesh"] = {"faces": len(faces), "vertices_scored": scores(vertex)}
    return out


def true_samples(views: ColmapViews, sequence: dict) -> dict:
    """The true depth and normal maps of each view seen through the model's camera (its pinhole
    ``K`` and size, the true pose): the true maps read by nearest neighbour at
    ``K_true K^-1 p`` (a change of intrinsics alone), NaN depth outside the true image."""
    K_true = torch.from_numpy(sequence["K"]).double()
    height_true, width_true = sequence["depths"].shape[1:]
    samples = {}
    for name, K, (height, width) in zip(views.names, views.K, views.sizes):
        index = int(Path(name).stem)
        pixels = pixel_grid(int(height), int(width), torch.float64).reshape(3, -1)
        source = K_true @ torch.linalg.solve(torch.from_numpy(K), pixels)
        u = (source[0] / source[2]).round().long()
        v = (source[1] / source[2]).round().long()
        inside = (u >= 0) & (u < width_true) & (v >= 0) & (v < height_true)
        depth = torch.full((int(height) * int(width),), float("nan"))
        normal = torch.zeros(3, int(height) * int(width))
        depth[inside] = torch.from_numpy(sequence["depths"][index])[v[inside], u[inside]]
        normal[:, inside] = torch.from_numpy(sequence["normals"][index])[:, v[inside], u[inside]]
        samples[name] = {"depth": depth.reshape(1, int(height), int(width)),
                         "normal": normal.reshape(3, int(height), int(width))}
    return samples


def main_bench(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--views", type=int, default=10)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--checkpoint", type=Path)
    args, extra = parser.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    out = args.out_dir
    sequence = render_sequence(args.seed, args.views, args.height, args.width)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for i, image in enumerate(sequence["images"]):
        write_rgb(out / "images" / f"{i:03d}.png", image)
    count = args.views
    truth = fuse_depth_maps(
        torch.from_numpy(sequence["depths"]), torch.from_numpy(sequence["K"]).expand(count, 3, 3),
        torch.from_numpy(sequence["poses"]),
        torch.from_numpy(sequence["images"]).permute(0, 3, 1, 2).float() / 255,
        [[j for j in range(count) if j != i] for i in range(count)],
        torch.from_numpy(sequence["normals"]))
    render_cloud_preview(out / "ground_truth_preview.png", truth.points, truth.colors,
                         sequence["poses"], title="ground-truth depth maps, fused")
    checkpoint = args.checkpoint or untrained_checkpoint(out / "untrained.pt")
    status = main(["reconstruct", str(out / "images"), str(out / "run"), "--checkpoint",
                   str(checkpoint), "--no-progress", *extra])
    if status == 0:
        print(json.dumps(json.loads((out / "run" / "timings.json").read_text()), indent=2))
        scores = score_reconstruction(out / "run", out / "images", sequence, truth.points)
        (out / "scores.json").write_text(json.dumps(
            {"checkpoint": str(args.checkpoint or "untrained"), "command": sys.argv, **scores},
            indent=2))
        print(json.dumps(scores, indent=2))
    return status


if __name__ == "__main__":
    sys.exit(main_bench())

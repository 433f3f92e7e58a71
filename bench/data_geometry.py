"""The camera geometry of DeMoN-layout data sets: baselines, rotations, depths and intrinsics of
the first two views of every scene, summarised per data set (quantiles), to compare synthetic
data against real captures.

    PYTHONPATH=.:python python bench/data_geometry.py demon=data/demon_samples \
        photo=data/photo [--json out.json]

Per scene (views 0 and 1): the baseline |c1 - c0| in metres, the relative rotation in degrees,
the 5th / 50th / 95th percentile of view 0's valid depth, the baseline over the median depth
(the parallax that decides how hard the pair is), the focal length over the image width and the
principal point's offset from the image centre as a fraction of the width / height.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

COLUMNS = ("baseline_m", "rotation_deg", "depth_p5", "depth_median", "depth_p95",
           "baseline_over_depth", "focal_over_width", "cx_offset", "cy_offset")


def scene_geometry(scene: Path) -> dict:
    K = np.loadtxt(scene / "cam.txt")
    poses = np.loadtxt(scene / "poses.txt").reshape(-1, 3, 4)
    centers = [-P[:, :3].T @ P[:, 3] for P in poses[:2]]
    R = poses[1][:, :3] @ poses[0][:, :3].T
    depth = np.load(scene / "0000.npy")
    valid = depth[np.isfinite(depth) & (depth > 0)]
    frame = next(p for p in sorted(scene.iterdir()) if p.name in ("0000.jpg", "0000.png"))
    with Image.open(frame) as image:
        width, height = image.size
    p5, median, p95 = np.percentile(valid, [5, 50, 95])
    baseline = float(np.linalg.norm(centers[1] - centers[0]))
    return {"baseline_m": baseline,
            "rotation_deg": float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))),
            "depth_p5": p5, "depth_median": median, "depth_p95": p95,
            "baseline_over_depth": baseline / median,
            "focal_over_width": K[0, 0] / width,
            "cx_offset": (K[0, 2] - (width - 1) / 2) / width,
            "cy_offset": (K[1, 2] - (height - 1) / 2) / height}


def summarise(root: Path) -> dict:
    scenes = sorted(p.parent for p in root.glob("*/poses.txt"))
    if not scenes:
        raise SystemExit(f"{root}: no scene folders with a poses.txt")
    rows = [scene_geometry(s) for s in scenes]
    table = {c: np.array([r[c] for r in rows]) for c in COLUMNS}
    return {"scenes": len(rows),
            "quantiles": {c: np.percentile(v, [5, 50, 95]).round(4).tolist()
                          for c, v in table.items()},
            "rows": {s.name: {c: round(float(r[c]), 4) for c in COLUMNS}
                     for s, r in zip(scenes, rows)}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="+", metavar="NAME=PATH", help="a DeMoN-layout root")
    parser.add_argument("--json", type=Path, help="also write the summary here")
    args = parser.parse_args(argv)
    result = {}
    for item in args.data:
        name, sep, path = item.partition("=")
        if not sep:
            parser.error(f"data: expected NAME=PATH, got {item!r}")
        result[name] = summarise(Path(path))
    print(f"{'data':<12} {'scenes':>6}  " + "  ".join(f"{c:>21}" for c in COLUMNS))
    print("(5th / 50th / 95th percentile over scenes)")
    for name, summary in result.items():
        cells = ["/".join(f"{v:.3g}" for v in summary["quantiles"][c]) for c in COLUMNS]
        print(f"{name:<12} {summary['scenes']:>6}  " + "  ".join(f"{c:>21}" for c in cells))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

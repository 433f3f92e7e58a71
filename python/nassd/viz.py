"""``nassd viz``: the paper's diagnostic pictures of one sample.

- ``overview.png``: reference image, ground-truth and predicted depth, normals, |error|.
- ``probability_offsets.png``: the plane-probability volume sliced relative to each pixel's
  ground-truth plane k*: the maps p_{k*+o}(u, v) for offsets o = -2..2 — a well-matched pixel is
  bright at o = 0 and dark elsewhere.
- ``probability_row.png``: the volume along one image row (x across, plane index down), the
  ground-truth plane of each column marked in white.
- ``distributions.png``: the softmax distribution over planes at chosen pixels, with the
  ground-truth plane (dashed red).
- ``nnet_slices.png``: NNet's output on each of its D/8 depth slices before the slices are
  summed and normalised into the normal map — each slice's direction (as a normal picture) and
  magnitude (its share of the sum), showing which depth range decides the normal where.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Optional

import torch
import torch.nn.functional as F

from .checkpoint import load_checkpoint, model_from_checkpoint
from .config import parse_size
from .datasets import ResizedDataset, build_dataset
from .distributed import choose_device
from .evaluate import parse_data_option, run_model, to_device
from .models import voxel_coordinates
from .pictures import (colorize, depth_picture, image_picture, line_plot, normal_picture,
                       prediction_overview, save_png, tile)


def plane_index(depth: torch.Tensor, mindepth: float, num_planes: int) -> torch.Tensor:
    """Fractional plane index of depths: plane k is at ``mindepth * D / k`` (DESIGN §2)."""
    return mindepth * num_planes / depth


def default_pixels(valid: torch.Tensor, count: int = 4) -> list[tuple[int, int]]:
    """``count`` (u, v) pixels with ground truth, spread over the image."""
    height, width = valid.shape
    candidates = [(width * i // 4, height * j // 4) for j in (1, 2, 3) for i in (1, 2, 3)]
    chosen = [p for p in candidates if valid[p[1], p[0]]]
    return (chosen or candidates)[:count]


def nnet_slice_outputs(model, batch: dict, ops: str) -> Optional[torch.Tensor]:
    """(S, 3, h, w) output of NNet's slice network on each slice, before the normalised sum.

    NNet's forward is rerun on its own input (caught by a hook) up to the slice network, whose
    ``reduce="none"`` gives the per-slice terms that ``normalized_sum`` would add up.
    """
    head = model.mvdnet.nnet
    if head is None:
        return None
    captured = {}
    hook = head.register_forward_hook(lambda m, args, out: captured.update(args=args))
    try:
        run_model(model, batch)
    finally:
        hook.remove()
    volume, depths, K = captured["args"][:3]
    h, w = volume.shape[-2:]
    with torch.no_grad():
        coords = voxel_coordinates(depths, K, h, w, dtype=torch.float32)
        x = head.wc0(torch.cat([coords.to(volume.dtype), volume], 1))
        for pool in head.pools:
            x = pool(x)
        per_slice = head.slices(x, reduce="none", ops=ops)        # (B, 3, S, h, w)
    return per_slice[0].permute(1, 0, 2, 3).float().cpu()


def draw_all(model, sample: dict, out_dir: Path, device: torch.device, ops: str,
             pixels: Optional[list[tuple[int, int]]] = None) -> list[Path]:
    """Write the pictures of the module docstring for one sample; returns their paths."""
    mvdnet = model.mvdnet
    D, mindepth = mvdnet.num_planes, mvdnet.mindepth
    batch = to_device({k: v[None] for k, v in sample.items() if isinstance(v, torch.Tensor)},
                      device)
    output = run_model(model, batch, return_probability=True)
    probability = output.probability[0].float().cpu()                   # (D, H, W)
    depth = output.final_depth[0, 0].float().cpu()
    gt = sample["depth"][0].float()
    valid = torch.isfinite(gt) & (gt >= mindepth) & (gt <= mindepth * D)
    gt_plane = plane_index(gt.clamp_min(1e-6), mindepth, D)
    zoom = max(1, 160 // gt.shape[1])  # small images are enlarged so captions fit
    written = []

    error = torch.where(valid, (depth - gt).abs(), torch.nan)
    pictures = [image_picture(sample["ref_image"]),
                depth_picture(gt, mask=valid), depth_picture(depth),
                colorize(error, 0.0, float(gt[valid].mean()) * 0.2 if valid.any() else 1.0)]
    captions = ["reference", "GT depth", "predicted depth", "|error| (0-20% mean)"]
    written.append(save_png(out_dir / "overview.png",
                            prediction_overview(pictures, captions, output, sample, scale=zoom)))

    k_star = gt_plane.round().long().clamp(0, D - 1)
    offsets = []
    for o in range(-2, 3):
        k = (k_star + o).clamp(0, D - 1)
        offsets.append(colorize(probability.gather(0, k[None])[0], 0.0, 1.0, mask=valid))
    written.append(save_png(out_dir / "probability_offsets.png",
                            tile(offsets, [f"p at GT plane {o:+d}" for o in range(-2, 3)],
                                 columns=5, scale=zoom)))

    row = gt.shape[0] // 2 if pixels is None else pixels[0][1]
    slab = colorize(probability[:, row, :], 0.0, float(probability[:, row, :].max()))
    columns = torch.nonzero(valid[row]).flatten()
    planes = k_star[row, columns].clamp(0, D - 1)
    slab[planes.numpy(), columns.numpy()] = 255
    scale = max(1, 256 // max(D, 1))
    written.append(save_png(out_dir / "probability_row.png",
                            tile([slab], [f"row {row}: planes (down) x columns"], 1, scale)))

    pixels = pixels or default_pixels(valid)
    plots = []
    for u, v in pixels:
        if not (0 <= v < gt.shape[0] and 0 <= u < gt.shape[1]):
            raise ValueError(f"--pixel {u},{v} is outside the {gt.shape[1]}x{gt.shape[0]} image")
        markers = [float(gt_plane[v, u])] if valid[v, u] else []
        plots.append(line_plot([probability[:, v, u].tolist()], markers=markers,
                               title=f"p(plane) at u={u} v={v}", xlabel="plane"))
    written.append(save_png(out_dir / "distributions.png", tile(plots, columns=2)))

    slices = nnet_slice_outputs(model, batch, ops)
    if slices is not None:
        magnitude = slices.norm(dim=1)                                     # (S, h, w)
        share = magnitude / magnitude.sum(0, keepdim=True).clamp_min(1e-12)
        pictures, captions = [], []
        for s in range(slices.shape[0]):
            direction = F.normalize(slices[s], dim=0)
            pictures += [normal_picture(direction), colorize(share[s], 0.0, 1.0)]
            captions += [f"slice {s} direction", f"slice {s} share"]
        written.append(save_png(out_dir / "nnet_slices.png",
                                tile(pictures, captions, columns=4, scale=4 * zoom)))
    return written


def parse_pixel(text: str) -> tuple[int, int]:
    try:
        u, v = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected U,V pixel coordinates, got {text!r}") from None
    return u, v


def add_viz_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "viz", help="diagnostic pictures of one sample (probability volume, NNet slices)",
        description="Draw the probability volume around the ground-truth depth, the plane "
                    "distribution at chosen pixels and each NNet slice's contribution to the "
                    "normal map, for one sample of a data set.")
    parser.add_argument("--checkpoint", required=True, type=Path, help="a nassd checkpoint")
    parser.add_argument("--data", metavar="NAME=PATH",
                        help="data set (default: the checkpoint's training data set)")
    parser.add_argument("--split", default="test", help="scene list / subset (default test)")
    parser.add_argument("--index", type=int, default=0, help="sample index (default 0)")
    parser.add_argument("--num-sources", type=int, help="source views (default: all others)")
    parser.add_argument("--size", type=parse_size, help="resize the inputs to HxW")
    parser.add_argument("--pixel", type=parse_pixel, action="append",
                        help="U,V pixel for a distribution plot (repeatable)")
    parser.add_argument("--out-dir", type=Path, default=Path("nassd_viz"), help="output folder")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--ops", choices=("fused", "reference"), default="fused",
                        help="nassd_ext kernels (default) or the pure-torch references")
    parser.set_defaults(func=run_viz)
    return parser


def run_viz(args: argparse.Namespace) -> int:
    device = choose_device(args.device)
    model, config = model_from_checkpoint(load_checkpoint(args.checkpoint), ops=args.ops,
                                          path=args.checkpoint)
    model.to(device)
    name, path = (parse_data_option(args.data) if args.data
                  else (config.data.dataset, config.data.path))
    dataset = ResizedDataset(build_dataset(name, path, args.split, args.num_sources), args.size)
    if not 0 <= args.index < len(dataset):
        raise ValueError(f"--index {args.index}: the data set has samples 0..{len(dataset) - 1}")
    written = draw_all(model, dataset[args.index], args.out_dir, device, args.ops, args.pixel)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0

"""How far bf16 autocast moves a model's outputs from float32, on the same inputs: the mean angle
between the two normal maps, each one's mean error against the true normals, and the median
relative depth difference, for a few test views of a DeMoN-layout data set.

    PYTHONPATH=.:python python bench/amp_normals.py models/nassd_synthetic_bf16.pt DATA \
        [--views 0 30 90] [--device cpu]

Asks whether mixed precision itself degrades the normals (the training log of a bf16 run showed
a higher normal term from the first steps; bench/RESULTS.md, "Two more cycles on a GPU").
"""

from __future__ import annotations

import argparse

import torch

from nassd.data.datasets import build_dataset
from nassd.models.inference import run_model
from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pixel angle (degrees) between two (B,3,H,W) vector fields."""
    cos = (torch.nn.functional.normalize(a, dim=1) * torch.nn.functional.normalize(b, dim=1)).sum(1)
    return torch.rad2deg(torch.acos(cos.clamp(-1, 1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model")
    parser.add_argument("data", help="DeMoN-layout folder with a test split and normals")
    parser.add_argument("--views", type=int, nargs="+", default=[0, 30, 90])
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    model = model_from_checkpoint(load_checkpoint(args.model))[0].float().to(device)
    data = build_dataset("synthetic", args.data, "test", num_sources=2)
    print(f"model {args.model}, data {args.data}, device {device}, torch {torch.__version__}")
    for index in args.views:
        sample = data[index]
        batch = {k: v[None].to(device) for k, v in sample.items() if torch.is_tensor(v)}
        full, mixed = run_model(model, batch, "none"), run_model(model, batch, "bf16")
        n32, n16 = full.final_normal.float(), mixed.final_normal.float()
        d32, d16 = full.final_depth.float(), mixed.final_depth.float()
        gt = batch["normal"]
        valid = (gt != 0).any(1)
        print(f"view {index}: fp32 vs bf16 normals {angle_deg(n32, n16).mean():.2f} deg apart; "
              f"error fp32 {angle_deg(n32, gt)[valid].mean():.2f}, "
              f"bf16 {angle_deg(n16, gt)[valid].mean():.2f} deg; "
              f"depth median relative difference {((d16 - d32).abs() / d32).median():.4f}")


if __name__ == "__main__":
    main()

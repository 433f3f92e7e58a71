"""The result row of one study job (bench/study_job.sh): what ran, where, how fast, and its
metrics per data set and region, as one JSON file.

    python bench/study_result.py --run b_seed0 --setting b --seed 0 --total 3000 ...
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from nassd.training.checkpoint import load_checkpoint

SETTINGS = {"a": "depth only", "b": "+ NNet (lambda_n = 3)",
            "c": "(b), then stage 2: consistency module + lambda_c L_c"}


def card_name(device: str) -> str:
    return torch.cuda.get_device_name() if device == "cuda" else "cpu"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for flag in ("--run", "--setting", "--commit", "--size"):
        parser.add_argument(flag, required=True)
    for flag in ("--seed", "--total", "--start-step", "--train-seconds", "--job-seconds"):
        parser.add_argument(flag, type=int, required=True)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--metrics", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    ckpt = load_checkpoint(args.checkpoint)
    config = ckpt["config"]
    stage = config["model"]["stage"]
    trained = int(ckpt["step"])             # steps of this checkpoint's own run
    steps = trained + (args.start_step if stage == 2 else 0)
    job_steps = steps - args.start_step
    metrics = json.loads(args.metrics.read_text())
    device = "cuda" if torch.cuda.is_available() and config["device"] != "cpu" else "cpu"
    row = {
        "run": args.run, "setting": args.setting, "description": SETTINGS[args.setting],
        "seed": args.seed, "stage": stage, "steps": steps, "total_steps": args.total,
        "card": card_name(device), "torch": torch.__version__, "commit": args.commit,
        "size": args.size, "batch": config["data"]["batch_size"],
        "planes": config["model"]["num_planes"], "lambda_n": config["loss"]["lambda_n"],
        "with_nnet": config["model"]["with_nnet"], "amp": config["amp"], "ops": config["ops"],
        "job": {"start_step": args.start_step, "steps": job_steps,
                "train_seconds": args.train_seconds, "job_seconds": args.job_seconds,
                "steps_per_s": job_steps / max(args.train_seconds, 1)},
        "metrics": metrics["results"],
    }
    args.out.write_text(json.dumps(row, indent=1))
    print(f"{args.run}: step {steps}/{args.total} on {row['card']}; "
          f"synthetic abs_rel {metrics['results']['synthetic']['all']['abs_rel']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

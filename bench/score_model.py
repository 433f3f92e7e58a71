"""Score a trained model against the untrained model of its own configuration, on the test split
of each data set, at one size; one JSON file with the card, torch, the model's commit and step,
and the metrics per data set and region of both.

    PYTHONPATH=.:python python bench/score_model.py models/nassd_synthetic_bf16.pt \
        --data synthetic=data/photo --data demon=data/demon_samples --size 240x320 \
        --json bench/results/cpu-model.json

The untrained model is ``nassd.training.loop.build_model(config)``: its weights follow from the
configuration's seed, as at step 0 of the run that trained the model. ``--against LABEL=MODEL``
(repeatable) scores MODEL too, in the row LABEL: e.g. the model a fine-tuning started from, or a
run on other data. A data set's name is its kind (synthetic, demon), optionally with a label
after a dash: ``synthetic-realism=PATH``. Each model's step and commit are in ``models``.
Every model is scored at the ground-truth depths of the first model's sweep range
``[mindepth, D * mindepth]``, or up to ``--max-depth``: models of different plane counts
compare on the same pixels. ``--no-untrained`` leaves out the untrained row (half the time).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint
from nassd.training.config import parse_size
from nassd.data.datasets import ResizedDataset, build_dataset
from nassd.evaluation.evaluator import evaluate_model
from nassd.evaluation.protocols import depth_range as protocol_range
from nassd.training.loop import build_model


def card_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="a checkpoint or an exported model")
    parser.add_argument("--data", action="append", required=True, metavar="NAME=PATH",
                        help="a DeMoN-layout data set (synthetic or demon), repeatable")
    parser.add_argument("--size", type=parse_size, default=(240, 320), help="HxW (default 240x320)")
    parser.add_argument("--against", action="append", default=[], metavar="LABEL=MODEL",
                        help="another model to score, in the row LABEL (repeatable)")
    parser.add_argument("--max-depth", type=float, default=None,
                        help="score ground truth up to this depth (default: the sweep's end)")
    parser.add_argument("--no-untrained", action="store_true",
                        help="leave out the untrained model of the configuration")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    ckpt = load_checkpoint(args.model)
    trained, config = model_from_checkpoint(ckpt, path=args.model)
    models = {"trained": trained}
    if not args.no_untrained:
        models["untrained"] = build_model(config)
    about = {"trained": {"path": str(args.model), "step": int(ckpt["step"]),
                         "commit": ckpt.get("commit")}}
    for item in args.against:
        label, sep, path = item.partition("=")
        if not sep or not label or label in models:
            raise SystemExit(f"--against must be LABEL=MODEL with a new label (not trained or "
                             f"untrained), got {item!r}")
        other = load_checkpoint(path)
        models[label] = model_from_checkpoint(other, path=path)[0]
        about[label] = {"path": path, "step": int(other["step"]), "commit": other.get("commit")}
    try:
        depth_range = protocol_range("nassd", config.model.mindepth, config.model.num_planes,
                                     args.max_depth)
    except ValueError as error:
        raise SystemExit(str(error)) from error
    results = {}
    for item in args.data:
        name, sep, path = item.partition("=")
        kind = name.partition("-")[0]
        if not sep or kind not in ("synthetic", "demon") or name in results:
            raise SystemExit(f"--data must be KIND=PATH or KIND-LABEL=PATH with KIND synthetic or "
                             f"demon, each name once, got {item!r}")
        dataset = ResizedDataset(build_dataset(kind, path, "test", None), tuple(args.size))
        results[name] = {}
        for label, model in models.items():
            start = time.perf_counter()
            report = evaluate_model(model.to(device), dataset, device, depth_range,
                                    progress=False, batch_size=4)
            results[name][label] = report.summary
            print(f"{name} {label}: abs_rel {report.summary['all']['abs_rel']:.4f} "
                  f"({len(dataset)} images, {time.perf_counter() - start:.0f} s)")
    row = {"model": str(args.model), "step": int(ckpt["step"]), "commit": ckpt.get("commit"),
           "models": about,
           "weights_dtype": ckpt.get("weights_dtype", "fp32"), "model_config": ckpt["config"]["model"],
           "size": list(args.size), "depth_range": list(depth_range), "card": card_name(device),
           "torch": torch.__version__,
           "command": " ".join(["python", "bench/score_model.py",
                               *(sys.argv[1:] if argv is None else map(str, argv))]),
           "results": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(row, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

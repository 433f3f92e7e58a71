"""``nassd evaluate``: the metrics of a checkpoint on data sets (the command-line front).

What is scored, and how: :mod:`nassd.evaluation.evaluator`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nassd.commands.options import add_planes_option, add_run_options, size_argument
from nassd.evaluation import protocols
from nassd.evaluation.evaluator import (evaluate_model, flatten, format_report, picture_writer,
                                        write_report)
from nassd.pictures.figure_options import add_format_option, figure_caption
from nassd.runtime.user_errors import smaller_size_on_out_of_memory, writable_dir


def parse_data_option(text: str) -> tuple[str, str]:
    """``"NAME=PATH"`` of ``--data`` -> (name, path), the name checked."""
    from nassd.training.config import DATASETS

    name, sep, path = text.partition("=")
    if not sep or name not in DATASETS or not path:
        raise ValueError(f"--data {text!r}: expected NAME=PATH with NAME one of "
                         f"{', '.join(DATASETS)}")
    return name, path


def add_evaluate_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "evaluate", help="depth/normal/disparity metrics of a checkpoint on data sets",
        description="Evaluate a checkpoint: Abs Rel, Abs diff, Abs R-Inv (L1-inv), Sq Rel, RMSE, "
                    "RMSE log, delta thresholds; normal angle statistics; disparity EPE, "
                    ">1/>3 px and KITTI D1 for rectified stereo; per planar/textureless region "
                    "where labels exist. Writes metrics.json and per_image.csv.")
    parser.add_argument("--checkpoint", type=Path,
                        help="a nassd checkpoint (default: the shipped model)")
    parser.add_argument("--data", action="append", default=[], metavar="NAME=PATH",
                        help="data set to evaluate (repeatable; default: the checkpoint's "
                             "training data set, test split; for the shipped model the "
                             "repository's DeMoN samples at 240x320)")
    parser.add_argument("--split", default="test", help="scene list / subset (default test)")
    parser.add_argument("--num-sources", type=int,
                        help="source views per sample (default: all other frames of a scene)")
    parser.add_argument("--size", type=size_argument,
                        help="resize inputs to HxW (multiples of 4) and score the resized grid "
                             "(default: native resolution, padded to multiples of 4)")
    parser.add_argument("--max-depth", type=float, nargs="?", const=10.0, metavar="METRES",
                        help="score depth at mindepth <= z* <= METRES, DPSNet's mask "
                             "(10 m if no value is given; default: the sweep range "
                             "[mindepth, D * mindepth]; --protocol dpsnet adds its N + 1 mean)")
    parser.add_argument("--protocol", choices=protocols.PROTOCOLS, default="nassd",
                        help="whose rules decide the pixels scored and how images are combined: "
                             "nassd (default; README, Evaluation protocols) or the released "
                             "code of NAS, DPSNet or PSMNet, quirks included")
    parser.add_argument("--max-samples", type=int, help="evaluate at most this many per data set")
    parser.add_argument("--batch-size", type=int, default=1,
                        help="images per forward pass (> 1 needs --size)")
    parser.add_argument("--out-dir", type=Path, default=Path("eval"), help="output folder")
    parser.add_argument("--pictures", type=int, default=0, metavar="N",
                        help="write the prediction figures of the first N images of each data "
                             "set into OUT_DIR/pictures (default 0)")
    add_format_option(parser)
    add_planes_option(parser)
    add_run_options(parser, fast=True)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_evaluate)
    return parser


def run_evaluate(args: argparse.Namespace) -> int:
    from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint
    from nassd.data.datasets import (STEREO_DATASETS, ResizedDataset, build_dataset,
                                     describe_sample)
    from nassd.runtime.distributed import choose_device

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1 (images per forward pass), got "
                         f"{args.batch_size}")
    if args.batch_size > 1 and args.size is None:
        raise ValueError("--batch-size > 1 needs --size HxW (images of one size to batch)")
    from nassd.training.shipped import SHIPPED_MODEL_SIZE, checkpoint_or_shipped, sample_data

    writable_dir(args.out_dir)
    checkpoint = checkpoint_or_shipped(args.checkpoint, "evaluate")
    device = choose_device(args.device)
    ckpt = load_checkpoint(checkpoint)
    model, config = model_from_checkpoint(ckpt, ops=args.ops, path=checkpoint,
                                          num_planes=args.planes)
    model.to(device)
    if args.fast:
        from nassd.models.inference import fast_inference

        model = fast_inference(model, device)
    data = [parse_data_option(d) for d in args.data]
    size = args.size
    if not data and args.checkpoint is None:  # the shipped model on the repository's samples
        data, size = [sample_data("evaluate")], size or SHIPPED_MODEL_SIZE
    data = data or [(config.data.dataset, config.data.path)]
    depth_range = protocols.depth_range(args.protocol, config.model.mindepth,
                                        config.model.num_planes, args.max_depth)
    summaries, rows = {}, {}
    for name, path in data:
        label = name if sum(n == name for n, _ in data) == 1 else f"{name}:{Path(path).name}"
        dataset = ResizedDataset(build_dataset(name, path, args.split, args.num_sources,
                                               normal_decoding=protocols.normal_decoding(
                                                   args.protocol)), size)
        shown = "x".join(map(str, size)) if size else "native-size"
        caption = (lambda i, d=dataset: figure_caption(checkpoint, ckpt["step"],
                                                       describe_sample(d, i)))
        with smaller_size_on_out_of_memory(f"{shown} images of --data {name}={path}"):
            report = evaluate_model(model, dataset, device, depth_range, name in STEREO_DATASETS,
                                    args.amp, args.max_samples, not args.no_progress,
                                    desc=label, batch_size=args.batch_size,
                                    protocol=args.protocol,
                                    on_prediction=picture_writer(args.out_dir / "pictures",
                                                                 label, args.pictures,
                                                                 args.figure_format, caption))
        if not report.summary.get("all", {}).get("images"):
            raise ValueError(f"--data {name}={path}: no image has ground truth to score "
                             f"(finite depth in [{depth_range[0]:g}, {depth_range[1]:g}] m, the "
                             "model's range): depth in other units, or all unknown?")
        summaries[label], rows[label] = report.summary, report.rows
    print(format_report(flatten(summaries)))
    if hasattr(model, "stage_times"):
        from nassd.models.inference import format_stage_times

        print(f"\ntime per image and stage (median): {format_stage_times(model.stage_times())}")
    json_path, csv_path = write_report(args.out_dir, summaries, rows, {
        "checkpoint": str(checkpoint), "step": int(ckpt["step"]),
        "num_planes": config.model.num_planes, "depth_range": list(depth_range),
        "protocol": args.protocol,
        "depth_protocol": "sweep range" if args.max_depth is None and args.protocol != "dpsnet"
        else "dpsnet"})
    print(f"\nwrote {json_path} and {csv_path}")
    return 0

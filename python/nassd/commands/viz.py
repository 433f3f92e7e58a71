"""``nassd viz``: the diagnostic figures of one sample (:mod:`nassd.pictures.inside`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from nassd.commands.evaluate import parse_data_option
from nassd.commands.options import add_planes_option, add_run_options, size_argument
from nassd.data.datasets import ResizedDataset, build_dataset, describe_sample
from nassd.pictures.figure_options import add_format_option, figure_caption
from nassd.runtime.distributed import choose_device
from nassd.training.checkpoint import load_checkpoint, model_from_checkpoint
from nassd.training.shipped import SHIPPED_MODEL_SIZE, checkpoint_or_shipped, sample_data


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
    parser.add_argument("--checkpoint", type=Path,
                        help="a nassd checkpoint (default: the shipped model)")
    parser.add_argument("--data", metavar="NAME=PATH",
                        help="data set (default: the checkpoint's training data set; with the "
                             "shipped model, the DeMoN samples of a source tree, "
                             "data/demon_samples)")
    parser.add_argument("--split", default="test", help="scene list / subset (default test)")
    parser.add_argument("--index", type=int, default=0, help="sample index (default 0)")
    parser.add_argument("--num-sources", type=int, help="source views (default: all others)")
    parser.add_argument("--size", type=size_argument,
                        help="resize the inputs to HxW (default: with the shipped model "
                             "240x320, the size it was trained at)")
    parser.add_argument("--pixel", type=parse_pixel, action="append",
                        help="U,V pixel for a distribution plot (repeatable)")
    parser.add_argument("--out-dir", type=Path, default=Path("nassd_viz"), help="output folder")
    add_format_option(parser)
    add_planes_option(parser)
    add_run_options(parser, amp=False)
    parser.set_defaults(func=run_viz)
    return parser


def run_viz(args: argparse.Namespace) -> int:
    device = choose_device(args.device)
    checkpoint = checkpoint_or_shipped(args.checkpoint, "viz")
    ckpt = load_checkpoint(checkpoint)
    model, config = model_from_checkpoint(ckpt, ops=args.ops, path=checkpoint,
                                          num_planes=args.planes)
    model.to(device)
    size = args.size
    if args.checkpoint is None:
        size = size or SHIPPED_MODEL_SIZE
    if args.data:
        name, path = parse_data_option(args.data)
    elif args.checkpoint is None:
        name, path = sample_data("viz")
    else:
        name, path = config.data.dataset, config.data.path
    dataset = ResizedDataset(build_dataset(name, path, args.split, args.num_sources), size)
    if not 0 <= args.index < len(dataset):
        raise ValueError(f"--index {args.index}: the data set has samples 0..{len(dataset) - 1}")
    caption = figure_caption(checkpoint, ckpt["step"],
                             describe_sample(dataset, args.index))
    from nassd.pictures.inside import draw_all  # matplotlib: loaded only when drawing
    written = draw_all(model, dataset[args.index], args.out_dir, device, args.ops, args.pixel,
                       args.figure_format, caption)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0

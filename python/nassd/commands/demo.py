"""``nassd demo``: the command-line front of :func:`nassd.training.demo.demo`."""

from __future__ import annotations

import argparse
from pathlib import Path

from nassd.commands.options import add_run_options, size_argument
from nassd.data.synthetic import TEXTURE_STYLES
from nassd.pictures.figure_options import add_format_option
from nassd.training.demo import demo


def add_demo_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "demo", help="synthesise scenes, train briefly, evaluate, write pictures (CPU minutes)",
        description="Generate synthetic scenes, train a small model for --budget-seconds, and "
                    "compare it with the untrained model on held-out scenes (and a DeMoN folder "
                    "with --demon-dir). Writes metrics.json and pictures/ into --out-dir.")
    parser.add_argument("--out-dir", type=Path, default=Path("nassd_demo"),
                        help="output folder (default ./nassd_demo)")
    parser.add_argument("--budget-seconds", type=float, default=180.0,
                        help="time for the whole demo (default 180)")
    parser.add_argument("--steps", type=int, default=100000,
                        help="most training steps (the budget usually stops it first)")
    parser.add_argument("--scenes", type=int, default=24, help="synthetic scenes (25%% test)")
    parser.add_argument("--size", type=size_argument,
                        help="image size HxW, multiples of 4 (default 64x96; with --pretrained "
                             "240x320)")
    parser.add_argument("--textures", choices=TEXTURE_STYLES,
                        help="synthetic texture style (default solid; with --pretrained photo)")
    parser.add_argument("--pretrained", type=Path, nargs="?", const=True, metavar="MODEL",
                        help="a trained checkpoint or exported model (alone: the shipped "
                             "model): score it instead of training one")
    parser.add_argument("--demon-dir", type=Path,
                        help="also evaluate on this DeMoN-layout folder, resized to --size")
    parser.add_argument("--pictures", type=int, default=4, help="pictures per data set")
    add_format_option(parser)
    parser.add_argument("--seed", type=int, default=0)
    add_run_options(parser, amp=False)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run_demo)
    return parser


def run_demo(args: argparse.Namespace) -> int:
    demo(args.out_dir, budget_seconds=args.budget_seconds, steps=args.steps, scenes=args.scenes,
         size=args.size, textures=args.textures, pretrained=args.pretrained,
         demon_dir=args.demon_dir, pictures=args.pictures, figure_format=args.figure_format,
         seed=args.seed, device=args.device, ops=args.ops, progress=not args.no_progress)
    return 0

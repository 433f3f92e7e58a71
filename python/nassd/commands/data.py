"""The data subcommands of the ``nassd`` command line: ``synth`` and ``prepare-normals``."""

from __future__ import annotations

import argparse
from pathlib import Path

from nassd.data.prepare_normals import prepare_normals
from nassd.data.synthetic import TEXTURE_STYLES, write_synthetic_dataset
from nassd.data.synthetic.realism import REALISM_PARTS, Realism


def add_synth_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``synth OUT --scenes N [--views V --height H --width W --seed S
    --textures solid|photo --realism [PARTS] --workers N]``."""
    parser = subparsers.add_parser(
        "synth", help="write a synthetic dataset in the DeMoN layout",
        description="Render random scenes of textured and textureless planes, boxes and "
                    "spheres with exact depth, normals and poses, in the DeMoN layout.")
    parser.add_argument("out", type=Path, help="output folder")
    parser.add_argument("--scenes", type=int, required=True, help="number of scenes")
    parser.add_argument("--views", type=int, default=3, help="views per scene (default 3)")
    parser.add_argument("--height", type=int, default=480, help="image height (default 480)")
    parser.add_argument("--width", type=int, default=640, help="image width (default 640)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--textures", choices=TEXTURE_STYLES, default="solid",
                        help="solid: smooth solid textures in rooms (default; no extra "
                             "package); photo: photographs (scikit-image's data images) on "
                             "rooms and open scenes, DeMoN-like camera paths")
    parser.add_argument("--realism", type=_realism, nargs="?", const=Realism.parse("all"),
                        default=Realism(), metavar="PARTS",
                        help="with --textures photo: closer to real captures; PARTS a "
                             f"comma-separated list of {', '.join(REALISM_PARTS)} (default "
                             "all): area lights with shadows, per-view exposure / white "
                             "balance / noise / blur / JPEG, wider intrinsics and DeMoN-like "
                             "parallax, tables / shelves / stools and thin poles")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes rendering scenes (default 1; the files do not depend "
                             "on it)")
    parser.set_defaults(func=run_synth)
    return parser


def run_synth(args: argparse.Namespace) -> None:
    if args.out.exists() and not args.out.is_dir():
        raise NotADirectoryError(f"{args.out} is a file, not a folder: give a folder to write "
                                 "the data set into")
    scenes = write_synthetic_dataset(args.out, args.scenes, args.views, args.height, args.width,
                                     args.seed, textures=args.textures, workers=args.workers,
                                     realism=args.realism)
    print(f"wrote {len(scenes)} scenes of {args.views} views to {args.out}")


def _realism(text: str) -> Realism:
    try:
        return Realism.parse(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_prepare_normals_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``prepare-normals DATA_DIR [--window 7]``."""
    parser = subparsers.add_parser(
        "prepare-normals", help="compute ground-truth normals from depth (NAS format)",
        description="For every frame of the scenes listed in DATA_DIR/train.txt and test.txt "
                    "(without them: of every sub-folder with a cam.txt), fit normals to the "
                    "depth map and write "
                    "DATA_DIR/new_normals/<scene>/<NNNN>_normal.npy.")
    parser.add_argument("data_dir", type=Path, help="DeMoN-layout dataset root")
    parser.add_argument("--window", type=int, default=7, help="plane-fit window (default 7)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing normal files")
    parser.set_defaults(func=run_prepare_normals)
    return parser


def run_prepare_normals(args: argparse.Namespace) -> None:
    written = prepare_normals(args.data_dir, args.window, args.overwrite)
    print(f"wrote {written} normal maps under {args.data_dir / 'new_normals'}")

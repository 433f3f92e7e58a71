"""What the commands share: the options of running a model (where, with which ops, in which
precision, with how many depth planes) and the size argument."""
from __future__ import annotations

import argparse

from nassd.training.config import parse_size


def size_argument(text: str) -> tuple[int, int]:
    """``parse_size`` as an argparse type: its message, not "invalid parse_size value"."""
    try:
        return parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def planes_argument(text: str) -> int:
    """``--planes`` as an argparse type: a whole number of depth planes, at least 2."""
    try:
        planes = int(text)
    except ValueError:
        planes = 0
    if planes < 2:
        raise argparse.ArgumentTypeError(f"expected a whole number of depth planes >= 2, "
                                         f"got {text!r}")
    return planes


def add_planes_option(parser: argparse.ArgumentParser) -> None:
    """``--planes``: run a trained model with another number of depth planes."""
    parser.add_argument("--planes", type=planes_argument,
                        help="depth planes to sweep (default: as many as the model was trained "
                             "with). The weights do not depend on the count: the nearest plane "
                             "stays, the sweep reaches mindepth x PLANES in finer steps of "
                             "inverse depth, at a cost that grows with the count")


def add_run_options(parser: argparse.ArgumentParser, *, amp: bool = True,
                    fast: bool = False) -> None:
    """``--device`` and ``--ops``; ``--amp`` unless ``amp=False``; ``--fast`` if ``fast``."""
    parser.add_argument("--device", default="auto",
                        help="auto (a GPU if there is one, else the CPU; default), cpu, cuda, "
                             "cuda:1, ...")
    parser.add_argument("--ops", choices=("fused", "reference"), default="fused",
                        help="nassd_ext kernels (default) or the pure-torch references")
    if amp:
        parser.add_argument("--amp", choices=("none", "bf16", "fp16"), default="none",
                            help="autocast precision of the network: bf16 (GPUs since "
                                 "Ampere, recent CPUs) or fp16 (GPUs) halve its memory; "
                                 "none: float32 (default)")
    if fast:
        parser.add_argument("--fast", action="store_true",
                            help="on a GPU: bf16, channels-last convolutions and torch.compile "
                                 "(eager if compiling fails); on the CPU: channels-last "
                                 "convolutions only; prints the time per stage")

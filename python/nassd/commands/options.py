"""The options every command that runs a model shares: where, with which ops, in which precision."""
from __future__ import annotations

import argparse


def add_run_options(parser: argparse.ArgumentParser, *, amp: bool = True,
                    fast: bool = False) -> None:
    """``--device`` and ``--ops``; ``--amp`` unless ``amp=False``; ``--fast`` if ``fast``."""
    parser.add_argument("--device", default="auto", help="auto (default), cpu, cuda, ...")
    parser.add_argument("--ops", choices=("fused", "reference"), default="fused",
                        help="nassd_ext kernels (default) or the pure-torch references")
    if amp:
        parser.add_argument("--amp", choices=("none", "bf16", "fp16"), default="none")
    if fast:
        parser.add_argument("--fast", action="store_true",
                            help="on a GPU: bf16, channels-last convolutions and torch.compile "
                                 "(eager if compiling fails); on the CPU: channels-last "
                                 "convolutions only; prints the time per stage")

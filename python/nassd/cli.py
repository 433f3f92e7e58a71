"""The ``nassd`` command line: demo, train, evaluate, infer, reconstruct, viz, bench, synth,
prepare-normals.

Each subcommand lives in its own module (``add_<name>_parser`` + ``run_<name>``); this file only
assembles them and turns the errors a user can fix (a missing file, a bad setting, a corrupt
checkpoint, a non-finite loss) into one line on stderr and exit status 1. ``--debug`` shows the
traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence

from nassd import __version__
from nassd.commands.bench import add_bench_parser
from nassd.training.checkpoint import CheckpointError
from nassd.commands.data import add_prepare_normals_parser, add_synth_parser
from nassd.commands.demo import add_demo_parser
from nassd.commands.evaluate import add_evaluate_parser
from nassd.commands.infer import add_infer_parser
from nassd.commands.reconstruct import add_reconstruct_parser
from nassd.runtime.user_errors import one_line
from nassd.training.loop import NonFiniteLossError
from nassd.commands.train import add_train_parser
from nassd.commands.viz import add_viz_parser

_USER_ERRORS = (FileNotFoundError, NotADirectoryError, ValueError, CheckpointError,
                NonFiniteLossError)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nassd", description="Normal-assisted multi-view stereo: depth and surface normals "
                                  "from posed images. Start with: nassd demo")
    parser.add_argument("--version", action="version", version=f"nassd {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (add_demo_parser, add_train_parser, add_evaluate_parser, add_infer_parser,
                add_viz_parser, add_bench_parser, add_synth_parser, add_prepare_normals_parser,
                add_reconstruct_parser):
        add(subparsers)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        status = args.func(args)
    except _USER_ERRORS as error:
        if args.debug:
            raise
        print(f"nassd {args.command}: error: {one_line(error)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"nassd {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0 if status is None else int(status)


if __name__ == "__main__":
    sys.exit(main())

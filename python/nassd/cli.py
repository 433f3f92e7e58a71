"""The ``nassd`` command line: demo, train, evaluate, infer, reconstruct, viz, bench, synth,
prepare-normals.

Each subcommand lives in its own module (``add_<name>_parser`` + ``run_<name>``); this file only
assembles them and turns the errors a user can fix (a missing file, a bad setting, a corrupt
checkpoint, a non-finite loss) into one line on stderr and exit status 1. ``--debug`` shows the
traceback instead. Every command's ``--help`` shows the options' defaults.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence

from nassd.runtime.threads import configure_environment

configure_environment()  # before the commands load torch: libgomp reads its wait policy once

from nassd import __version__  # noqa: E402
from nassd.commands.bench import add_bench_parser  # noqa: E402
from nassd.training.checkpoint import CheckpointError  # noqa: E402
from nassd.commands.data import add_prepare_normals_parser, add_synth_parser  # noqa: E402
from nassd.commands.demo import add_demo_parser  # noqa: E402
from nassd.commands.evaluate import add_evaluate_parser  # noqa: E402
from nassd.commands.infer import add_infer_parser  # noqa: E402
from nassd.commands.reconstruct import add_reconstruct_parser  # noqa: E402
from nassd.runtime.user_errors import one_line  # noqa: E402
from nassd.training.loop import NonFiniteLossError  # noqa: E402
from nassd.commands.train import add_train_parser  # noqa: E402
from nassd.commands.viz import add_viz_parser  # noqa: E402


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help lines that end with ``(default X)`` where an option has a default and its text
    does not already say it (argparse's ArgumentDefaultsHelpFormatter also prints "None")."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("default" in text or default is None or default is False or default == []
                or default == argparse.SUPPRESS or not action.option_strings):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, (list, tuple)) else default
        return f"{text} (default {str(shown).replace('%', '%%')})".lstrip()


class CommandParser(argparse.ArgumentParser):
    """The parser of ``nassd`` and of each of its commands: help with defaults."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)


_USER_ERRORS = (FileNotFoundError, NotADirectoryError, ValueError, CheckpointError,
                NonFiniteLossError)


def build_parser() -> argparse.ArgumentParser:
    parser = CommandParser(
        prog="nassd", description="Normal-assisted multi-view stereo: depth and surface normals "
                                  "from posed images. Start with: nassd demo")
    parser.add_argument("--version", action="version", version=f"nassd {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                       parser_class=CommandParser)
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

"""``nassd bench``: runs the benchmark scripts of the source tree (``bench/``).

The benchmarks are scripts of the repository, not part of the installed package; from an
installed copy this command says where to find them.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

BENCHMARKS = {"ops": "bench_ops.py", "train": "bench_train.py"}


def bench_dir() -> Path:
    """``bench/`` of the source checkout this package is imported from (python/nassd/commands/../..)."""
    return Path(__file__).resolve().parents[3] / "bench"


def add_bench_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "bench", help="run the benchmarks of the source tree (bench/)",
        description="Run bench/bench_ops.py (ops vs their pure-torch references) and/or "
                    "bench/bench_train.py (a training step); extra arguments are passed on.")
    parser.add_argument("which", nargs="?", choices=(*BENCHMARKS, "all"), default="all")
    parser.add_argument("extra", nargs=argparse.REMAINDER, help="arguments for the script")
    parser.set_defaults(func=run_bench)
    return parser


def run_bench(args: argparse.Namespace) -> int:
    names = list(BENCHMARKS) if args.which == "all" else [args.which]
    scripts = [bench_dir() / BENCHMARKS[n] for n in names]
    missing = [s for s in scripts if not s.is_file()]
    if missing:
        print(f"benchmark script(s) not found: {', '.join(map(str, missing))}.\n"
              "The benchmarks live in the bench/ folder of the nassd source repository; run "
              "them from a checkout, e.g. python bench/bench_ops.py", file=sys.stderr)
        return 1
    status = 0
    for script in scripts:
        print(f"$ {sys.executable} {script} {' '.join(args.extra)}", flush=True)
        status = max(status, subprocess.call([sys.executable, str(script), *args.extra]))
    return status

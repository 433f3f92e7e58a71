"""Plots of benchmark results, studies and training logs (the figures of ``nassd.pictures.plots``).

    PYTHONPATH=.:python python bench/plot_results.py memory bench/results/train-h200.json \
        --out bench/results/train-h200.png
    python bench/plot_results.py study bench/results/study-cpu/*.json --key abs_rel --out study.png
    python bench/plot_results.py steps runs/a/val_log.csv runs/b/val_log.csv --key abs_rel \
        --out abs_rel.png

Runs are labelled by file name (``study``) or by the run folder of the log (``steps``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from nassd.pictures.figures import save_figure
from nassd.pictures.plots import memory_vs_resolution, metric_over_steps, read_json, study_bars


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("kind", choices=("memory", "study", "steps"))
    parser.add_argument("files", nargs="+", type=Path,
                        help="memory: one train-*.json; study: metrics.json files; "
                             "steps: train_log.csv / val_log.csv files")
    parser.add_argument("--key", default="abs_rel", help="metric of study and steps plots")
    parser.add_argument("--dataset", default="synthetic", help="data set of a study plot")
    parser.add_argument("--out", type=Path, required=True,
                        help="output file; its suffix (.png, .pdf, .svg) picks the format")
    args = parser.parse_args()
    if args.kind == "memory" and len(args.files) != 1:
        parser.error("memory takes one benchmark result file")
    try:
        if args.kind == "memory":
            fig = memory_vs_resolution(read_json(args.files[0]))
        elif args.kind == "study":
            fig = study_bars({p.stem: read_json(p) for p in args.files}, args.key, args.dataset)
        else:
            fig = metric_over_steps({p.parent.name: p for p in args.files}, args.key)
    except (OSError, ValueError) as error:
        parser.error(str(error))
    print(f"wrote {save_figure(fig, args.out, args.out.suffix.lstrip('.') or 'png')}")


if __name__ == "__main__":
    main()

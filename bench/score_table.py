"""The Markdown table of a score_model.py file: one row per data set, region and model, with the
columns of bench/RESULTS.md's shipped-model table (depth in the sweep range; normals pooled over
pixels; "–" where a data set has no ground-truth normals).

    python bench/score_table.py bench/results/cpu-model.json [--regions all textureless]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

COLUMNS = (("Abs Rel", "abs_rel", 3), ("Abs diff", "abs_diff", 3), ("RMSE", "rmse", 3),
           ("δ<1.25", "delta_1_25", 3), ("normal mean°", "normal_mean", 1),
           ("normal median°", "normal_median", 1), ("% normals <30°", "normal_pct_30", 1))


def model_name(row: dict, label: str) -> str:
    """``label (step N)`` from the file's ``models`` entry; the untrained model is step 0."""
    if label == "untrained":
        return "untrained"
    step = row.get("models", {}).get(label, {}).get("step")
    return label if step is None else f"{label} (step {step})"


def cell(metrics: dict, key: str, digits: int) -> str:
    value = metrics.get(key)
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value:.{digits}f}"


def table(row: dict, regions=("all",)) -> str:
    lines = ["| data / region | model | " + " | ".join(c[0] for c in COLUMNS) + " |",
             "|---|---|" + "---|" * len(COLUMNS)]
    for data, models in row["results"].items():
        for region in regions:
            for label, summary in models.items():
                if region not in summary:
                    continue
                metrics = summary[region]
                views = metrics.get("images")
                where = f"{data} ({views} views) / {region}" if views else f"{data} / {region}"
                values = " | ".join(cell(metrics, key, digits) for _, key, digits in COLUMNS)
                lines.append(f"| {where} | {model_name(row, label)} | {values} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path, help="a JSON file written by bench/score_model.py")
    parser.add_argument("--regions", nargs="+", default=["all"],
                        help="regions to list (all, planar, textureless)")
    args = parser.parse_args(argv)
    print(table(json.loads(args.file.read_text()), tuple(args.regions)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The table of a seeded study (bench/study_synthetic.sh): each setting's mean and spread over
seeds, and the paired difference per seed, for each data set.

Settings (a) depth only, (b) + NNet, (c) + consistency share a training seed when they share a
``_seed<N>`` suffix: (b) and (a) start from the same seed's weights and see the same batches,
(c) continues that seed's (b). A paired difference (b - a, c - a, c - b) per seed removes the
seed's own luck; its mean over the seeds, its sample standard deviation, and how many seeds it
favours tell whether one setting beats another at this scale. The t statistic is the mean over
its standard error (n - 1 degrees of freedom; |t| > 3.18 is p < 0.05 two-sided for 4 seeds).

    python bench/study_table.py OUT_DIR [--json bench/results/study-cpu-seeds.json]
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
from pathlib import Path

SETTINGS = {"a": "(a) depth only", "b": "(b) + NNet", "c": "(c) + consistency"}
PAIRS = (("b", "a"), ("c", "a"), ("c", "b"))
METRICS = ("abs_rel", "rmse", "delta_1_25", "normal_mean")
LOWER_IS_BETTER = {"abs_rel": True, "rmse": True, "delta_1_25": False, "normal_mean": True}


def read_runs(out_dir: Path) -> dict[str, dict[int, dict]]:
    """{setting: {seed: metrics.json's results}} from OUT_DIR/eval_<setting>_seed<N>/."""
    runs: dict[str, dict[int, dict]] = {}
    for path in sorted(out_dir.glob("eval_*_seed*/metrics.json")):
        match = re.fullmatch(r"eval_([abc])_seed(\d+)", path.parent.name)
        if match:
            runs.setdefault(match[1], {})[int(match[2])] = json.loads(path.read_text())["results"]
    if not runs:
        raise SystemExit(f"{out_dir}: no eval_<a|b|c>_seed<N>/metrics.json; run the study first")
    return runs


def spread(values: list[float]) -> dict:
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else float("nan")
    return {"mean": mean, "sd": sd, "n": len(values), "values": values}


def paired(first: dict[int, float], second: dict[int, float], lower_is_better: bool) -> dict:
    seeds = sorted(set(first) & set(second))
    diffs = [first[s] - second[s] for s in seeds]
    row = spread(diffs) if diffs else {"mean": float("nan"), "sd": float("nan"), "n": 0}
    se = row["sd"] / math.sqrt(row["n"]) if row["n"] > 1 else float("nan")
    row["t"] = row["mean"] / se if se and se == se else float("nan")
    row["seeds"] = seeds
    row["first_better"] = sum((d < 0) == lower_is_better and d != 0 for d in diffs)
    return row


def table(runs: dict[str, dict[int, dict]]) -> dict:
    datasets = sorted({name for by_seed in runs.values() for r in by_seed.values() for name in r})
    out: dict = {"settings": {}, "pairs": {}}
    for dataset in datasets:
        for metric in METRICS:
            per_setting = {
                setting: {seed: r[dataset]["all"][metric] for seed, r in by_seed.items()
                          if dataset in r and metric in r[dataset]["all"]
                          and r[dataset]["all"][metric] == r[dataset]["all"][metric]}
                for setting, by_seed in runs.items()}
            for setting, values in per_setting.items():
                if values:
                    out["settings"].setdefault(f"{dataset}/{metric}", {})[setting] = {
                        **spread([values[s] for s in sorted(values)]), "seeds": sorted(values)}
            for first, second in PAIRS:
                if per_setting.get(first) and per_setting.get(second):
                    out["pairs"].setdefault(f"{dataset}/{metric}", {})[f"{first}-{second}"] = \
                        paired(per_setting[first], per_setting[second], LOWER_IS_BETTER[metric])
    return out


def markdown(result: dict) -> str:
    lines = ["| data / metric | setting | mean | sd | per seed |", "|---|---|---|---|---|"]
    for key, settings in result["settings"].items():
        for setting, row in sorted(settings.items()):
            values = ", ".join(f"{v:.3f}" for v in row["values"])
            lines.append(f"| {key} | {SETTINGS[setting]} | {row['mean']:.3f} | {row['sd']:.3f} | "
                         f"{values} |")
    lines += ["", "| data / metric | pair | mean difference | sd | t | seeds where the first "
              "is better |", "|---|---|---|---|---|---|"]
    for key, pairs in result["pairs"].items():
        for pair, row in pairs.items():
            lines.append(f"| {key} | {pair} | {row['mean']:+.3f} | {row['sd']:.3f} | "
                         f"{row['t']:+.2f} | {row['first_better']} of {row['n']} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--json", type=Path, help="write the table and every run's metrics here")
    parser.add_argument("--command", default="", help="the study's command, kept in the JSON")
    args = parser.parse_args()
    runs = read_runs(args.out_dir)
    result = table(runs)
    print(markdown(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"command": args.command, **result, "runs": runs},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

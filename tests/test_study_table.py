"""bench/study_table.py: the seeded study's means, spreads and paired differences per seed."""
import json
import math
import statistics
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import study_table  # noqa: E402


def write_eval(root: Path, run: str, abs_rel: float, normal_mean=float("nan")) -> None:
    folder = root / f"eval_{run}"
    folder.mkdir(parents=True)
    metrics = {"abs_rel": abs_rel, "rmse": 2 * abs_rel, "delta_1_25": 1 - abs_rel,
               "normal_mean": normal_mean}
    (folder / "metrics.json").write_text(json.dumps(
        {"results": {"synthetic": {"all": metrics}}}))


def test_paired_differences_per_seed_and_their_t(tmp_path):
    a = {0: 0.40, 1: 0.30, 2: 0.50, 3: 0.45}
    b = {0: 0.35, 1: 0.28, 2: 0.41, 3: 0.46}   # better on three seeds of four
    for seed in a:
        write_eval(tmp_path, f"a_seed{seed}", a[seed])
        write_eval(tmp_path, f"b_seed{seed}", b[seed], normal_mean=30.0 + seed)
    write_eval(tmp_path, "c_seed0", 0.38, normal_mean=29.0)   # (c) of one seed only
    result = study_table.table(study_table.read_runs(tmp_path))
    row = result["settings"]["synthetic/abs_rel"]["a"]
    assert row["mean"] == pytest.approx(statistics.fmean(a.values()))
    assert row["sd"] == pytest.approx(statistics.stdev(a.values()))
    diffs = [b[s] - a[s] for s in sorted(a)]
    pair = result["pairs"]["synthetic/abs_rel"]["b-a"]
    assert pair["mean"] == pytest.approx(statistics.fmean(diffs))
    assert pair["t"] == pytest.approx(statistics.fmean(diffs)
                                      / (statistics.stdev(diffs) / math.sqrt(4)))
    assert pair["first_better"] == 3 and pair["n"] == 4
    # delta_1_25 is higher-is-better: b's lower Abs Rel makes its delta higher on those seeds.
    assert result["pairs"]["synthetic/delta_1_25"]["b-a"]["first_better"] == 3
    assert result["pairs"]["synthetic/abs_rel"]["c-a"]["seeds"] == [0]
    # (a) has no normals: no normal row for it, none of its pairs.
    assert set(result["settings"]["synthetic/normal_mean"]) == {"b", "c"}
    assert "b-a" not in result["pairs"].get("synthetic/normal_mean", {})
    assert (f"| synthetic/abs_rel | b-a | {statistics.fmean(diffs):+.3f} | "
            f"{statistics.stdev(diffs):.3f} | {pair['t']:+.2f} | 3 of 4 |"
            in study_table.markdown(result))


def test_an_empty_folder_says_to_run_the_study(tmp_path):
    with pytest.raises(SystemExit, match="run the study first"):
        study_table.read_runs(tmp_path)

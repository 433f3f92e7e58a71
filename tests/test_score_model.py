"""bench/score_model.py: a model scored against the untrained one or against another model, on
labelled data sets; every number in its JSON is computed from the models it names."""
import json
import sys
from pathlib import Path

import pytest

from cli_helpers import tiny_config, write_tiny_data
from nassd.training.checkpoint import save_checkpoint
from nassd.training.compact_checkpoint import export_model
from nassd.training.loop import build_model

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import score_model  # noqa: E402
import score_table  # noqa: E402


def test_scores_against_other_models_on_labelled_sets(tmp_path):
    data = write_tiny_data(tmp_path / "data")
    config = tiny_config(data, tmp_path)
    source = save_checkpoint({"step": 7, "config": config.to_dict(),
                              "model": build_model(config).state_dict()}, tmp_path / "fp32.pt")
    exported = export_model(source, tmp_path / "bf16.pt", "bf16", commit="abc1234")
    out = tmp_path / "score.json"
    score_model.main([str(exported), "--against", f"start={source}", "--data", f"synthetic={data}",
                      "--data", f"synthetic-again={data}", "--size", "32x48", "--json", str(out)])
    row = json.loads(out.read_text())
    assert row["models"]["start"] == {"path": str(source), "step": 7, "commit": None}
    assert row["models"]["trained"]["commit"] == "abc1234"
    assert set(row["results"]) == {"synthetic", "synthetic-again"}
    first, again = row["results"]["synthetic"], row["results"]["synthetic-again"]
    assert set(first) == {"trained", "untrained", "start"}
    assert first["trained"]["all"]["abs_rel"] == again["trained"]["all"]["abs_rel"]
    # the same weights, once rounded to bf16: close, and not the same numbers; the untrained
    # model of the configuration is those weights (the seed's), unrounded
    trained, start = first["trained"]["all"]["abs_rel"], first["start"]["all"]["abs_rel"]
    assert trained == pytest.approx(start, rel=0.05) and trained != start
    assert first["untrained"]["all"]["abs_rel"] == pytest.approx(start, rel=1e-6)
    # the table lists every data set and model of the file, with the file's numbers
    lines = score_table.table(row).splitlines()
    assert len(lines) == 2 + 2 * 3
    start_row = next(line for line in lines if line.startswith("| synthetic-again (")
                     and "| start (step 7) |" in line)
    assert f"| {start:.3f} |" in start_row and start_row.count("|") == 2 + 1 + 7
    for bad in (["--data", "nyu=PATH"], ["--data", f"synthetic={data}"],
                ["--against", f"trained={source}"], ["--against", str(source)]):
        with pytest.raises(SystemExit, match="KIND=PATH|LABEL=MODEL"):
            score_model.main([str(exported), "--data", f"synthetic={data}", *bad,
                              "--json", str(out)])


def test_max_depth_caps_the_scored_pixels_and_the_untrained_row_can_be_left_out(tmp_path):
    data = write_tiny_data(tmp_path / "data")
    config = tiny_config(data, tmp_path)
    model = save_checkpoint({"step": 3, "config": config.to_dict(),
                             "model": build_model(config).state_dict()}, tmp_path / "m.pt")
    mindepth, planes = config.model.mindepth, config.model.num_planes
    rows = {}
    for cap in (None, mindepth * planes / 2):
        out = tmp_path / f"score_{cap}.json"
        flags = [] if cap is None else ["--max-depth", str(cap)]
        score_model.main([str(model), "--data", f"synthetic={data}", "--size", "32x48",
                          "--no-untrained", "--json", str(out), *flags])
        rows[cap] = json.loads(out.read_text())
    full, capped = rows[None], rows[mindepth * planes / 2]
    assert full["depth_range"] == [mindepth, mindepth * planes]
    assert capped["depth_range"] == [mindepth, mindepth * planes / 2]
    assert set(full["results"]["synthetic"]) == {"trained"}
    assert (full["results"]["synthetic"]["trained"]["all"]["abs_rel"]
            != capped["results"]["synthetic"]["trained"]["all"]["abs_rel"])
    with pytest.raises(SystemExit, match="--max-depth must exceed"):
        score_model.main([str(model), "--data", f"synthetic={data}", "--max-depth",
                          str(mindepth / 2), "--json", str(tmp_path / "bad.json")])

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


def test_scores_against_another_model_on_labelled_sets(tmp_path):
    data = write_tiny_data(tmp_path / "data")
    config = tiny_config(data, tmp_path)
    source = save_checkpoint({"step": 0, "config": config.to_dict(),
                              "model": build_model(config).state_dict()}, tmp_path / "fp32.pt")
    exported = export_model(source, tmp_path / "bf16.pt", "bf16")
    out = tmp_path / "score.json"
    score_model.main([str(exported), "--against", str(source), "--data", f"synthetic={data}",
                      "--data", f"synthetic-again={data}", "--size", "32x48", "--json", str(out)])
    row = json.loads(out.read_text())
    assert row["against"] == str(source) and set(row["results"]) == {"synthetic", "synthetic-again"}
    first, again = row["results"]["synthetic"], row["results"]["synthetic-again"]
    assert set(first) == {"trained", "against"}
    assert first["trained"]["all"]["abs_rel"] == again["trained"]["all"]["abs_rel"]
    # the same weights, once rounded to bf16: close, and not the same numbers
    trained, against = first["trained"]["all"]["abs_rel"], first["against"]["all"]["abs_rel"]
    assert trained == pytest.approx(against, rel=0.05) and trained != against
    untrained = tmp_path / "untrained.json"
    score_model.main([str(exported), "--data", f"synthetic={data}", "--size", "32x48",
                      "--json", str(untrained)])
    assert set(json.loads(untrained.read_text())["results"]["synthetic"]) == {"trained",
                                                                               "untrained"}
    for bad in ("nyu=PATH", f"synthetic={data}"):
        with pytest.raises(SystemExit, match="KIND=PATH"):
            score_model.main([str(exported), "--data", f"synthetic={data}", "--data", bad,
                              "--json", str(out)])

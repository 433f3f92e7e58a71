"""tools/mutation_run.py on a two-file project of its own, and the committed list against the
sources (a snippet that moved or changed must be re-pointed, not silently skipped)."""
import json
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
import mutation_run  # noqa: E402

LIB = "def add(a, b):\n    return a + b\n"
TEST = "from lib import add\n\n\ndef test_add():\n    assert add(2, 3) == 5\n"
MUTANTS = '''
[[mutant]]
id = "add-minus"
kind = "python"
file = "lib.py"
find = "return a + b"
replace = "return a - b"
tests = ["tests/test_lib.py"]
bug = "subtracts"

[[mutant]]
id = "add-swapped"
kind = "python"
file = "lib.py"
find = "return a + b"
replace = "return b + a"
tests = ["tests/test_lib.py::test_add"]
bug = "arguments swapped"
equivalent = "addition commutes"
'''


@pytest.fixture
def project(tmp_path, monkeypatch):
    (tmp_path / "tests").mkdir()
    (tmp_path / "lib.py").write_text(LIB)
    (tmp_path / "tests" / "test_lib.py").write_text(TEST)
    (tmp_path / "mutants.toml").write_text(MUTANTS)
    monkeypatch.setattr(mutation_run, "REPO", tmp_path)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    return tmp_path


def test_plants_runs_reverts_and_scores(project):
    assert mutation_run.main(["--list", "mutants.toml", "--out", "out.json"]) == 0
    assert (project / "lib.py").read_text() == LIB
    result = json.loads((project / "out.json").read_text())
    status = {r["id"]: r["status"] for r in result["rows"]}
    assert status == {"add-minus": "killed", "add-swapped": "survived"}
    assert result["survivors"] == [{"id": "add-swapped", "file": "lib.py",
                                    "bug": "arguments swapped",
                                    "equivalent": "addition commutes"}]
    summary = result["summary"]["python"]
    assert summary["kill_rate"] == 0.5 and summary["kill_rate_without_equivalent"] == 1.0
    assert result["facts"]["machine"].endswith("CPU") and result["not_run"] == []
    # A run of one mutant keeps the other's row and lists nothing as not run.
    assert mutation_run.main(["--list", "mutants.toml", "--out", "out.json",
                              "--only", "add-minus"]) == 0
    result = json.loads((project / "out.json").read_text())
    assert [r["id"] for r in result["rows"]] == ["add-minus", "add-swapped"]


def test_a_snippet_not_found_stops_before_anything_changes(project, capsys):
    (project / "lib.py").write_text(LIB.replace("a + b", "b + a"))
    assert mutation_run.main(["--list", "mutants.toml", "--out", "out.json"]) == 2
    assert "add-minus: snippet found 0 times in lib.py" in capsys.readouterr().err
    assert (project / "lib.py").read_text() == LIB.replace("a + b", "b + a")
    assert not (project / "out.json").exists()


def test_failing_baseline_stops_the_run(project, capsys):
    (project / "tests" / "test_lib.py").write_text(TEST.replace("== 5", "== 6"))
    assert mutation_run.main(["--list", "mutants.toml", "--out", "out.json"]) == 1
    assert "the unmutated tests do not pass" in capsys.readouterr().err
    assert not (project / "out.json").exists()


def test_the_committed_list_matches_the_sources():
    repo = Path(__file__).resolve().parent.parent
    mutants = mutation_run.load_mutants(repo / mutation_run.DEFAULT_LIST)
    mutation_run.check_snippets(mutants)  # raises naming every mutant whose snippet moved
    assert {m["kind"] for m in mutants} == {"python", "cpp"}

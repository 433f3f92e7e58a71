"""The GPU study's loop (bench/study_job.sh, bench/study_drive.py) end to end at a tiny size.

Two preemptible jobs of one run on the CPU: the first trains 3 of 6 steps and packs its
checkpoint, the driver files it, the second resumes from the carried parts to step 6; the
report then tabulates both rows and plots them. Everything is written under tmp_path.
Marked slow (about a minute: 14 interpreter starts): the study runs on a GPU machine, and
`pytest --slow` checks its loop before a study is started.
"""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cli_helpers import TINY_MODEL

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import study_drive  # noqa: E402


@pytest.fixture
def study_env(tmp_path):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump({"model": TINY_MODEL, "efficient": True,
                                      "checkpoint_activations": True}))
    env = dict(os.environ, STUDY_BUILD="0", STUDY_SIZE="32x48", STUDY_SCENES="6",
               STUDY_PLANES="8", STUDY_BATCH="2", STUDY_LOADERS="0", STUDY_DEVICE="cpu",
               STUDY_CONFIG=str(config), STUDY_WORK=str(tmp_path / "work"),
               STUDY_CARRIED=str(tmp_path / "carried"), NASSD_COMMIT="test", PYTHON=sys.executable,
               OMP_NUM_THREADS="1")
    return env


def job(env, out: Path, total: int, steps: int):
    proc = subprocess.run(["bash", str(REPO / "bench" / "study_job.sh"), "b_seed0", "b", "0",
                           str(total), str(steps)], env=dict(env, OUT=str(out)), cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((out / "result.json").read_text())


@pytest.mark.slow
def test_two_jobs_resume_and_are_filed_and_reported(tmp_path, study_env):
    results, carried = tmp_path / "results", tmp_path / "carried"
    drive = ["--results", str(results), "--carried", str(carried)]
    first = job(study_env, tmp_path / "job1", 6, 3)
    assert first["run"] == "b_seed0" and first["steps"] == 3
    assert study_drive.main(drive + ["collect", "b_seed0", str(tmp_path / "job1")]) == 0
    assert sorted(p.name for p in (carried / "b_seed0").iterdir()) == ["checkpoint.0of1.pt"]
    second = job(study_env, tmp_path / "job2", 6, 3)
    assert second["steps"] == 6
    assert study_drive.main(drive + ["collect", "b_seed0", str(tmp_path / "job2")]) == 0
    card = study_drive.card_slug(second["card"])
    rows = sorted((results / f"study-{card}").glob("b_seed0_step*.json"))
    assert [json.loads(p.read_text())["steps"] for p in rows] == [3, 6]
    # The second job continued the first from its packed checkpoint: 3 steps from step 3.
    assert second["job"]["start_step"] == 3 and second["job"]["steps"] == 3
    with open(results / f"study-{card}" / "b_seed0_step00006" / "train_log.csv") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps and min(steps) > 3 and steps[-1] == 6, steps
    assert study_drive.main(drive + ["report", "--card", card]) == 0
    assert (results / f"study-{card}" / "abs_rel_over_steps.png").stat().st_size > 0

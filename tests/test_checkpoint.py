"""Checkpoints: atomic writes, rotation, RNG round trips, clear errors for bad files."""
import random

import numpy as np
import pytest
import torch

from nassd.checkpoint import (FORMAT, VERSION, CheckpointError, CheckpointManager,
                              capture_rng_state, latest_checkpoint, load_checkpoint,
                              restore_rng_state, save_atomic)


def _state(step):
    return {"config": {}, "model": {"w": torch.full((2,), float(step))}}


def test_manager_keeps_last_and_best(tmp_path):
    manager = CheckpointManager(tmp_path, keep_last=2)
    for step, metric in ((1, 0.5), (2, 0.2), (3, 0.4), (4, 0.3)):
        manager.save(_state(step), step, metric)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["best.pt", "step_00000003.pt", "step_00000004.pt"]
    best = load_checkpoint(tmp_path / "best.pt")
    assert best["step"] == 2 and best["metric"] == 0.2
    assert latest_checkpoint(tmp_path).name == "step_00000004.pt"
    # A new manager on the folder remembers the best metric.
    CheckpointManager(tmp_path, keep_last=2).save(_state(5), 5, 0.25)
    assert load_checkpoint(tmp_path / "best.pt")["step"] == 2


def test_atomic_write_leaves_old_file_when_save_fails(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.pt"
    save_atomic({"format": FORMAT, "version": VERSION, "step": 1, **_state(1)}, path)

    def broken_save(obj, file):
        file.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_atomic(_state(2), path)
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]   # no temporary left behind


def test_corrupt_and_foreign_files_name_the_file(tmp_path):
    truncated = tmp_path / "truncated.pt"
    save_atomic({"format": FORMAT, "version": VERSION, "step": 1, **_state(1)}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:40])
    with pytest.raises(CheckpointError, match="truncated.pt cannot be read"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt is not a nassd checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")


def test_rng_state_round_trip_through_a_file(tmp_path):
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    save_atomic({"rng": capture_rng_state()}, tmp_path / "rng.pt")
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    restore_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True)["rng"])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected

"""Checkpoints: atomic writes, checksums, rotation, RNG round trips, clear errors for bad files."""
import random

import numpy as np
import pytest
import torch

from nassd.runtime.atomic import atomic_write
from nassd.training.checkpoint import (FORMAT, TRUST_UNVERIFIED, VERSION, CheckpointError,
                                       CheckpointManager, capture_rng_state, latest_checkpoint,
                                       load_checkpoint, newest_intact_checkpoint,
                                       restore_rng_state, save_atomic, save_checkpoint,
                                       state_checksum)


def _state(step):
    return {"config": {}, "model": {"w": torch.full((2,), float(step))}}


def _checkpoint(step):
    """A complete checkpoint of ``_state(step)``, as CheckpointManager writes it."""
    ckpt = {"format": FORMAT, "version": VERSION, "step": step, **_state(step)}
    return {**ckpt, "checksum": state_checksum(ckpt)}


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


def test_best_exists_from_the_first_checkpoint_on_with_or_without_a_metric(tmp_path):
    # A run stopped before its first metric (an error's last-step save, all steps skipped)
    # still leaves the best.pt that the README's next commands name.
    manager = CheckpointManager(tmp_path, keep_last=5)
    manager.save(_state(1), 1, None)
    assert load_checkpoint(tmp_path / "best.pt")["step"] == 1
    manager.save(_state(2), 2, None)            # no metric yet: the newest
    assert load_checkpoint(tmp_path / "best.pt")["step"] == 2
    manager.save(_state(3), 3, 0.5)             # the first metric wins over none
    manager.save(_state(4), 4, None)            # and a later checkpoint without one keeps it
    assert load_checkpoint(tmp_path / "best.pt")["step"] == 3
    CheckpointManager(tmp_path, keep_last=5).save(_state(5), 5, None)
    assert load_checkpoint(tmp_path / "best.pt")["step"] == 3


def test_atomic_write_leaves_old_file_when_a_write_fails(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_atomic(_checkpoint(1), path)
    with pytest.raises(OSError, match="disk full"):
        with atomic_write(path, "wb") as file:
            file.write(b"partial")
            raise OSError("disk full")
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]   # no temporary left behind


def test_corrupt_and_foreign_files_name_the_file(tmp_path):
    truncated = tmp_path / "truncated.pt"
    save_atomic(_checkpoint(1), truncated)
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


def test_empty_file_is_named_not_a_crash(tmp_path):
    (tmp_path / "step_00000001.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"step_00000001.pt is empty \(0 bytes\)"):
        load_checkpoint(tmp_path / "step_00000001.pt")


def test_manager_replaces_an_empty_best_and_removes_dead_temporaries(tmp_path):
    (tmp_path / "best.pt").write_bytes(b"")
    (tmp_path / ".step_00000002.pt.tmp999999999").write_bytes(b"")  # a killed writer's
    with pytest.warns(UserWarning, match="best.pt is empty"):
        manager = CheckpointManager(tmp_path, keep_last=2)
    assert not (tmp_path / ".step_00000002.pt.tmp999999999").exists()
    manager.save(_state(3), 3, 0.5)
    assert load_checkpoint(tmp_path / "best.pt")["step"] == 3


def test_flipped_bytes_fail_the_checksum(tmp_path):
    CheckpointManager(tmp_path).save({"config": {}, "model": {"w": torch.arange(64.0)}}, 1)
    path = tmp_path / "step_00000001.pt"
    data = bytearray(path.read_bytes())
    at = bytes(data).find(torch.arange(64.0).numpy().tobytes())  # the tensor's stored bytes
    assert at > 0
    data[at + 100] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="step_00000001.pt is damaged.*checksum"):
        load_checkpoint(path)


def test_newest_intact_checkpoint_falls_back_past_a_truncated_one(tmp_path):
    manager = CheckpointManager(tmp_path, keep_last=3)
    for step in (1, 2):
        manager.save(_state(step), step)
    newest = tmp_path / "step_00000002.pt"
    newest.write_bytes(newest.read_bytes()[:200])
    with pytest.warns(UserWarning, match="step_00000002.pt cannot be read.*falling back to "
                                         "step_00000001.pt"):
        path, ckpt = newest_intact_checkpoint(tmp_path)
    assert path.name == "step_00000001.pt" and ckpt["step"] == 1
    (tmp_path / "step_00000001.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="no intact checkpoint.*step_00000001.pt is empty"):
        newest_intact_checkpoint(tmp_path)


class _RunsCode:
    """Pickled as a call of print: what weights_only loading refuses."""

    def __reduce__(self):
        return (print, ("loaded",))


def test_a_pickled_object_is_refused_with_the_reason(tmp_path, capsys):
    path = tmp_path / "code.pt"
    torch.save({**_checkpoint(1), "extra": _RunsCode()}, path)
    with pytest.raises(CheckpointError) as raised:
        load_checkpoint(path)
    message = str(raised.value)
    assert "\n" not in message and "code.pt holds objects other than tensors" in message
    assert "Unsupported global: GLOBAL" in message and "print" in message   # the reason
    assert "weights_only" not in message and capsys.readouterr().out == ""


@pytest.mark.parametrize("step", [-5, 2.5, "3", None])
def test_a_step_that_is_not_a_count_is_refused(tmp_path, step):
    # A valid checksum over a bad step: a resumed run would start before step 0 (or crash).
    path = save_checkpoint({**_state(1), "step": step}, tmp_path / "step_00000001.pt")
    with pytest.raises(CheckpointError, match=rf"step_00000001.pt has step {step!r}: expected "
                                              r"an integer >= 0"):
        load_checkpoint(path)


def test_a_version_1_checkpoint_is_refused_unless_trusted(tmp_path, monkeypatch):
    path = tmp_path / "old.pt"
    save_atomic({"format": FORMAT, "version": 1, "step": 4, **_state(4)}, path)  # no checksum
    monkeypatch.delenv(TRUST_UNVERIFIED, raising=False)
    with pytest.raises(CheckpointError, match=rf"old.pt has format version 1, written without "
                                              rf"a checksum.*set {TRUST_UNVERIFIED}=1"):
        load_checkpoint(path)
    monkeypatch.setenv(TRUST_UNVERIFIED, "1")
    with pytest.warns(UserWarning, match="old.pt has format version 1.*loading it unverified"):
        assert load_checkpoint(path)["step"] == 4


def test_a_checksum_is_verified_whatever_the_version_says(tmp_path, monkeypatch):
    # A version-2 file whose version entry was changed to 1 keeps its checksum: it is checked
    # (and the changed entry fails it), not waved through as an unverifiable old file.
    monkeypatch.setenv(TRUST_UNVERIFIED, "1")
    path = tmp_path / "edited.pt"
    save_atomic({**_checkpoint(1), "version": 1}, path)
    with pytest.raises(CheckpointError, match="edited.pt is damaged.*checksum"):
        load_checkpoint(path)

"""``nassd train`` refuses settings, data and run folders that cannot work, in one line.

Each case would otherwise train silently wrong (a negative learning rate, reversed gradients)
or end in a traceback; here it is exit status 1 and one line on stderr naming the value.
"""
import builtins
import errno
import io
import os

import pytest
import torch

from cli_helpers import run_cli, tiny_config, write_tiny_config, write_tiny_data
from nassd.training.checkpoint import load_checkpoint, save_checkpoint
from nassd.training.loop import train


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_tiny_data(tmp_path_factory.mktemp("tiny_data"))


def one_line_error(capsys, *args) -> str:
    """Run ``nassd train ARGS``; it must fail with status 1 and a single line on stderr."""
    assert run_cli("train", "--no-progress", *args) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("args, message", [
    (["--set", "optim.warmup_steps=-5"], "optim.warmup_steps must be >= 0 (0: no warm-up), "
                                         "got -5"),
    (["--set", "optim.grad_clip=-1"], "optim.grad_clip must be a finite gradient norm > 0"),
    (["--set", "optim.grad_clip=0"], "optim.grad_clip must be a finite gradient norm > 0"),
    (["--lr", "0"], "optim.lr (--lr) must be a finite learning rate > 0"),
    (["--lr=-1e-4"], "optim.lr (--lr) must be a finite learning rate > 0"),
    (["--time-budget=-1"], "time_budget (--time-budget) must be > 0 seconds"),
    (["--time-budget", "0"], "time_budget (--time-budget) must be > 0 seconds"),
    (["--set", "optim.step_size=0"], "optim.step_size must be >= 1"),
    (["--set", "optim.lr=abc"], "optim.lr must be a number or null, got 'abc'"),
    (["--set", "data.batch_size=four"], "data.batch_size must be an integer, got 'four'"),
    (["--set", "data.batch_size=2.5"], "data.batch_size must be an integer, got 2.5"),
    (["--set", "steps=true"], "steps must be an integer, got True"),
    (["--set", "data.crop=[32, x]"], "data.crop[1] must be an integer, got 'x'"),
    (["--set", "optim.betas=[0.9, 1.5]"], "optim.betas must be two numbers in [0, 1)"),
    (["--set", "model.mindepth=-0.5"], "model.mindepth must be a finite depth > 0"),
    (["--set", "data.jitter=maybe"], "data.jitter must be true or false, got 'maybe'"),
])
def test_settings_that_cannot_work_are_refused(data_dir, tmp_path, capsys, args, message):
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, tmp_path / "run")
    err = one_line_error(capsys, "--config", config, "--steps", 1, *args)
    assert message in err
    assert not (tmp_path / "run").exists()   # refused before anything was written


def test_wrong_types_in_a_config_file_name_the_key_and_the_file(data_dir, tmp_path, capsys):
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, tmp_path / "run",
                               optim={"lr": "abc"})
    err = one_line_error(capsys, "--config", config, "--steps", 1)
    assert f"optim.lr must be a number or null, got 'abc' (in {config})" in err


def test_a_batch_larger_than_the_data_set_is_refused(data_dir, tmp_path, capsys):
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, tmp_path / "run")
    err = one_line_error(capsys, "--config", config, "--steps", 1, "--batch-size", 100000)
    # The tiny data set's two training scenes of three views: 6 samples.
    assert "--batch-size) 100000 is larger than the 6 training samples" in err
    assert "use at most 6" in err
    assert not (tmp_path / "run").exists()   # the run folder it made for nothing is removed


def test_a_zero_focal_length_names_the_camera_file(data_dir, tmp_path, capsys):
    import shutil
    data = shutil.copytree(data_dir, tmp_path / "data")
    cam = data / "scene_00000" / "cam.txt"
    rows = [line.split() for line in cam.read_text().splitlines()]
    rows[0][0] = "0"
    cam.write_text("\n".join(" ".join(row) for row in rows) + "\n")
    config = write_tiny_config(tmp_path / "tiny.yaml", data, tmp_path / "run")
    err = one_line_error(capsys, "--config", config, "--steps", 2)
    # read_scene's camera check (data/camera_checks.py), before any sample is built
    assert f"{cam}: focal lengths must be positive pixels, got fx=0," in err


def test_a_file_as_out_dir_is_refused(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    out.write_text("not a folder")
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, out)
    err = one_line_error(capsys, "--config", config, "--steps", 1)
    assert f"--out-dir {out} is a file, not a folder" in err
    assert out.read_text() == "not a folder"


def test_a_read_only_out_dir_is_refused(data_dir, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    # A read-only file system under the folder (chmod does not stop root, who runs some tests):
    # every open for writing of a path inside it fails with EROFS.
    real_open, real_os_open = builtins.open, os.open
    inside = str(out) + os.sep

    def refuse(path):
        if str(path).startswith(inside):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    def fake_open(file, mode="r", *args, **kwargs):
        if any(c in mode for c in "wax+"):
            refuse(file)
        return real_open(file, mode, *args, **kwargs)

    def fake_os_open(path, flags, *args, **kwargs):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            refuse(path)
        return real_os_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    monkeypatch.setattr(os, "open", fake_os_open)
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, out)
    err = one_line_error(capsys, "--config", config, "--steps", 1)
    assert f"--out-dir {out} is not writable (Read-only file system)" in err
    assert list(out.iterdir()) == []


def test_a_full_disk_at_the_start_names_the_config_file(data_dir, tmp_path, capsys,
                                                        monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    real_open = builtins.open

    class NoSpace:
        """A file whose writes fail as on a full disk."""

        def __init__(self, file):
            self.file = file

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __getattr__(self, name):
            return getattr(self.file, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.file.close()

    def fake_open(file, mode="r", *args, **kwargs):
        opened = real_open(file, mode, *args, **kwargs)
        return NoSpace(opened) if "config.yaml" in os.path.basename(str(file)) else opened

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, out)
    err = one_line_error(capsys, "--config", config, "--steps", 1)
    assert f"cannot write {out / 'config.yaml'}: the disk is full (No space left on device)" \
        in err
    assert sorted(p.name for p in out.iterdir()) == []   # no half file, no temporary


def resaved(path, **changes):
    """Rewrite the checkpoint at ``path`` with ``changes`` and a valid checksum."""
    ckpt = {k: v for k, v in load_checkpoint(path).items()
            if k not in ("format", "version", "checksum")}
    save_checkpoint({**ckpt, **changes}, path)


def with_model(saved, **changes):
    return {**saved, "model": {**saved["model"], **changes}}


def with_optim(saved, **changes):
    return {**saved, "optim": {**saved["optim"], **changes}}


def one_parameter_less(optimizer):
    (group,) = optimizer["param_groups"]
    return {**optimizer, "param_groups": [{**group, "params": group["params"][:-1]}]}


@pytest.mark.parametrize("change, message", [
    # Weights of feature_base 4 under a config that says 8.
    (lambda ckpt: {"config": with_model(ckpt["config"], feature_base=8)},
     "{path}: its weights do not fit the model of its own config (size mismatch"),
    (lambda ckpt: {"optimizer": one_parameter_less(ckpt["optimizer"])},
     "{path}: its optimizer state does not fit the model (loaded state dict contains a "
     "parameter group that doesn't match the size of optimizer's group)"),
    (lambda ckpt: {"step": -5}, "{path} has step -5: expected an integer >= 0"),
    # A run saved with a setting the flags would refuse is refused on resume as well.
    (lambda ckpt: {"config": with_optim(ckpt["config"], warmup_steps=-5)},
     "optim.warmup_steps must be >= 0"),
], ids=["config-does-not-fit-weights", "optimizer-does-not-fit", "negative-step",
        "setting-out-of-range"])
def test_a_checkpoint_that_cannot_be_resumed_is_refused(data_dir, tmp_path, capsys, change,
                                                        message):
    run = tmp_path / "run"
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, run, ckpt_every=1)
    assert run_cli("train", "--config", config, "--steps", 1, "--no-progress") == 0
    path = run / "checkpoints" / "step_00000001.pt"
    resaved(path, **change(load_checkpoint(path)))
    err = one_line_error(capsys, "--config", config, "--steps", 2, "--resume")
    assert message.format(path=path) in err


def test_numbers_yaml_reads_as_strings_are_trained_with(data_dir, tmp_path):
    # PyYAML (YAML 1.1) reads 3e-4 and 2e0, without a decimal point, as strings.
    config = tiny_config(data_dir, tmp_path / "run", **{"optim.lr": "3e-4", "steps": "2e0"})
    assert config.optim.lr == 3e-4 and config.steps == 2
    result = train(config, progress=False)
    state = torch.load(result.checkpoint, weights_only=True)
    assert result.step == 2 and state["optimizer"]["param_groups"][0]["lr"] == 3e-4


def test_a_lock_won_on_a_lock_file_removed_meanwhile_is_taken_again(tmp_path, monkeypatch):
    from nassd.training import run_folder

    out = tmp_path / "run"
    out.mkdir()
    real_open, opened = os.open, []

    def open_then_lose_it(path, flags, *args):
        fd = real_open(path, flags, *args)
        opened.append(path)
        if len(opened) == 1:
            # The previous holder ends between this run's open and its flock: it removes the
            # file, and a lock on the removed file would guard nothing.
            os.unlink(path)
        return fd

    monkeypatch.setattr(run_folder.os, "open", open_then_lose_it)
    with run_folder.locked_run_folder(out):
        assert len(opened) == 2
        with pytest.raises(run_folder.RunFolderError,
                           match=rf"is in use by another training run \(pid {os.getpid()} on "):
            with run_folder.locked_run_folder(out):
                pass
    assert list(out.iterdir()) == []

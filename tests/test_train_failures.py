"""Training as a separate process meets signals, kill -9 and a full disk, and loses nothing.

Each test starts ``nassd train`` (or a resume) as a subprocess on the tiny model, acts on it by
its PID at a chosen moment, and checks what is left in the run folder. The runs around it that
nothing acts on (the run to resume, the run after a kill) are made in this process: an
interpreter's start costs seconds.
"""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cli_helpers import run_cli, write_tiny_config, write_tiny_data
from nassd.training.checkpoint import load_checkpoint, step_checkpoints
from nassd.runtime.logging_utils import read_csv_log

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "python"),
                                                    os.environ.get("PYTHONPATH", "")])}
TRAIN = [sys.executable, "-m", "nassd.cli", "train", "--no-progress"]
IN_PROCESS = TRAIN[3:]   # the same command line for run_cli


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_tiny_data(tmp_path_factory.mktemp("tiny_data"))


def wait_for(condition, process, seconds=240.0):
    """Poll ``condition()`` until it holds; fail if the process ends first or time runs out."""
    deadline = time.monotonic() + seconds
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"training ended early ({process.returncode}): "
                        f"{process.stderr.read().decode()[-2000:]}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail("training made no progress in time")
        time.sleep(0.05)


def logged_steps(run: Path) -> int:
    try:
        return len(read_csv_log(run / "train_log.csv"))
    except (FileNotFoundError, KeyError, ValueError):
        return 0


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_saves_a_checkpoint_and_exits(data_dir, tmp_path, signum):
    run = tmp_path / "run"
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, run)
    process = subprocess.Popen(TRAIN + ["--config", str(config), "--steps", "1000",
                                        "--ckpt-every", "1000"],
                               env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    wait_for(lambda: logged_steps(run) >= 2, process)
    os.kill(process.pid, signum)
    out, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signum, err.decode()[-2000:]
    # The step under way was finished and saved: the checkpoint is the last logged step.
    (saved,) = step_checkpoints(run / "checkpoints")
    step = load_checkpoint(saved)["step"]
    assert step == logged_steps(run) >= 2
    assert f"trained to step {step} ({signal.Signals(signum).name})" in out.decode()


def test_kill_during_the_log_rewrite_of_a_resume_loses_no_row(data_dir, tmp_path):
    run = tmp_path / "run"
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, run, ckpt_every=1)
    assert run_cli(*IN_PROCESS, "--config", config, "--steps", 2) == 0
    assert logged_steps(run) == 2
    # The resume drops the rows after its checkpoint by rewriting the log; it is killed inside
    # that rewrite, once rows are being written.
    ready = tmp_path / "rewriting"
    script = textwrap.dedent(f"""
        import csv, pathlib, sys, time
        def stall(self, rows):
            pathlib.Path({str(ready)!r}).write_text("1")
            time.sleep(600)
        csv.DictWriter.writerows = stall
        from nassd.cli import main
        sys.exit(main({TRAIN[3:] + ["--config", str(config), "--steps", "3", "--resume"]!r}))
    """)
    process = subprocess.Popen([sys.executable, "-c", script], env=ENV,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    wait_for(ready.exists, process)
    os.kill(process.pid, signal.SIGKILL)
    process.communicate(timeout=60)
    assert [row["step"] for row in read_csv_log(run / "train_log.csv")] == [1, 2]
    assert run_cli(*IN_PROCESS, "--config", config, "--steps", 3, "--resume") == 0
    assert [row["step"] for row in read_csv_log(run / "train_log.csv")] == [1, 2, 3]
    assert sorted(p.name for p in run.iterdir() if p.name.startswith(".")) == []


def test_a_full_disk_names_the_checkpoint(data_dir, tmp_path):
    run = tmp_path / "run"
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, run)
    # `ulimit -f 64` during the run: files of at most 64 KiB, so the config and the log fit and a
    # checkpoint does not. The limit is lifted before the interpreter exits (its shutdown maps
    # files, which the limit would turn into SIGBUS).
    script = textwrap.dedent(f"""
        import resource, sys
        from nassd.cli import main
        hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, hard))
        status = main({TRAIN[3:] + ["--config", str(config), "--steps", "1"]!r})
        resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
        sys.exit(status)
    """)
    result = subprocess.run([sys.executable, "-c", script], env=ENV, capture_output=True)
    err = result.stderr.decode()
    assert result.returncode == 1, err[-2000:]
    assert "Traceback" not in err
    assert f"cannot write {run / 'checkpoints' / 'step_00000001.pt'}: the disk is full" in err
    assert list((run / "checkpoints").iterdir()) == []   # no half file, no temporary


def test_a_second_run_into_a_held_folder_is_refused_and_a_dead_ones_lock_is_not(data_dir,
                                                                                tmp_path,
                                                                                capsys):
    run = tmp_path / "run"
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, run)
    first = subprocess.Popen(TRAIN + ["--config", str(config), "--steps", "1000",
                                      "--ckpt-every", "1000", "--seed", "1"],
                             env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: logged_steps(run) >= 1, first)
        capsys.readouterr()
        assert run_cli(*IN_PROCESS, "--config", config, "--steps", 2) == 1
        err = capsys.readouterr().err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert f"--out-dir {run} is in use by another training run (pid {first.pid} on " in err
        # The first run's folder is as it would be alone: its seed, its rows only.
        assert "seed: 1\n" in (run / "config.yaml").read_text()
        assert not (run / "checkpoints").exists()
    finally:
        first.kill()
        first.communicate(timeout=60)
    # kill -9 leaves the lock file, but no process holds its lock: the next run goes ahead.
    assert (run / ".lock").read_text().startswith(f"pid {first.pid} ")
    rows = logged_steps(run)
    assert run_cli(*IN_PROCESS, "--config", config, "--steps", 2) == 0
    assert logged_steps(run) == 2 and rows >= 1
    assert not (run / ".lock").exists()   # removed by the run that held it last

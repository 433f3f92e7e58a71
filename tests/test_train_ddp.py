"""DDP: two gloo processes (torchrun) train like one process on the same global batch."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import nassd
import nassd_ext
from cli_helpers import write_tiny_config, write_tiny_data
from nassd.training.config import load_config
from nassd.runtime.logging_utils import read_csv_log
from nassd.training.loop import train

STEPS = 2


def _parameters(path: Path) -> dict:
    state = torch.load(path, weights_only=True)["model"]
    # BatchNorm running statistics are per process under DDP (rank 0's are kept): parameters only.
    return {k: v for k, v in state.items()
            if "running_" not in k and "num_batches_tracked" not in k}


def test_two_processes_match_one_with_accumulation(tmp_path):
    data_dir = write_tiny_data(tmp_path / "data")
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, tmp_path / "ddp",
                               steps=STEPS, ckpt_every=STEPS)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(
        [str(Path(nassd.__file__).parents[1]), str(Path(nassd_ext.__file__).parents[1])]))
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               "--nproc_per_node", "2", "-m", "nassd.cli", "train", "--config", str(config),
               "--batch-size", "1", "--device", "cpu", "--no-progress"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]

    # One process, the same two samples per step as two micro-batches of one.
    single = load_config(config)
    single.out_dir = str(tmp_path / "single")
    single.data.batch_size, single.accumulate = 1, 2
    result = train(single, progress=False)

    ddp_losses = [row["total"] for row in read_csv_log(tmp_path / "ddp" / "train_log.csv")]
    assert ddp_losses == pytest.approx(result.losses, rel=1e-4)
    ddp_params = _parameters(tmp_path / "ddp" / "checkpoints" / f"step_{STEPS:08d}.pt")
    single_params = _parameters(result.checkpoint)
    for key, value in single_params.items():
        torch.testing.assert_close(ddp_params[key], value, rtol=1e-3, atol=1e-5, msg=key)

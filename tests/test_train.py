"""Training: exact resume, non-finite losses, stage 2, and clear errors for bad inputs."""
import pytest
import torch

from cli_helpers import TINY_MODEL, run_cli, write_tiny_config, write_tiny_data
from nassd.config import TrainConfig, apply_overrides
from nassd.logging_utils import read_csv_log
from nassd.train import NonFiniteLossError, train


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_tiny_data(tmp_path_factory.mktemp("tiny_data"))


def tiny_config(data_dir, out_dir, **overrides) -> TrainConfig:
    # CPU: exact repeatability needs deterministic kernels (cuDNN backward is not).
    values = {f"model.{k}": v for k, v in TINY_MODEL.items()}
    values.update({"data.path": str(data_dir), "data.batch_size": 2, "data.crop": [32, 32],
                   "ops": "reference", "out_dir": str(out_dir), "log_every": 1,
                   "ckpt_every": 2, "device": "cpu", **overrides})
    return apply_overrides(TrainConfig(), values)


def test_kill_and_resume_continues_the_same_losses(data_dir, tmp_path):
    straight = train(tiny_config(data_dir, tmp_path / "straight", steps=5), progress=False)
    assert len(straight.losses) == 5
    # "Killed" after the step-2 checkpoint: a run to step 3 whose step 3 was never saved.
    first = train(tiny_config(data_dir, tmp_path / "resumed", steps=3, ckpt_every=2),
                  progress=False)
    assert first.losses == straight.losses[:3]
    (tmp_path / "resumed" / "checkpoints" / "step_00000003.pt").unlink()
    torch.manual_seed(1234)  # a fresh process would have other RNG states: they are restored
    resumed = train(tiny_config(data_dir, tmp_path / "resumed", steps=5), resume="latest",
                    progress=False)
    assert resumed.losses == pytest.approx(straight.losses[2:], rel=1e-6, abs=1e-7)
    # The log reads as one run: step 3 of the dead run is replaced, not duplicated.
    steps = [row["step"] for row in read_csv_log(tmp_path / "resumed" / "train_log.csv")]
    assert steps == [1, 2, 3, 4, 5]


def test_nonfinite_loss_names_step_and_batch(data_dir, tmp_path, monkeypatch):
    import nassd.train as train_module

    class PoisonedLoss(train_module.NASLoss):
        calls = 0

        def forward(self, *args, **kwargs):
            terms = super().forward(*args, **kwargs)
            PoisonedLoss.calls += 1
            if PoisonedLoss.calls == 2:
                terms["total"] = terms["total"] * float("nan")
            return terms

    monkeypatch.setattr(train_module, "NASLoss", PoisonedLoss)
    with pytest.raises(NonFiniteLossError, match=r"step 2 .*batch samples: #\d+ \(.*scene_"):
        train(tiny_config(data_dir, tmp_path / "nan", steps=3), progress=False)
    PoisonedLoss.calls = 0
    result = train(tiny_config(data_dir, tmp_path / "skip", steps=3, skip_nonfinite=True),
                   progress=False)
    assert result.skipped == 1 and len(result.losses) == 2


def test_stage2_starts_from_stage1(data_dir, tmp_path):
    stage1 = train(tiny_config(data_dir, tmp_path / "s1", steps=1), progress=False)
    config = tiny_config(data_dir, tmp_path / "s2", steps=2, init_from=str(stage1.checkpoint),
                         **{"model.stage": 2, "model.consistency_base": 4,
                            "model.consistency_levels": 2})
    result = train(config, progress=False)
    state = torch.load(result.checkpoint, weights_only=True)
    first = torch.load(stage1.checkpoint, weights_only=True)
    # MVDNet is frozen in stage 2: its weights are the stage-1 ones; Adam runs at 1e-4.
    key = next(k for k in first["model"] if k.startswith("mvdnet.") and "weight" in k)
    assert torch.equal(state["model"][key], first["model"][key])
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-4)
    with pytest.raises(ValueError, match="--init-from"):
        train(tiny_config(data_dir, tmp_path / "s2b", steps=1, **{"model.stage": 2}),
              progress=False)


def test_cli_errors_name_the_problem(data_dir, tmp_path, capsys):
    config = write_tiny_config(tmp_path / "tiny.yaml", data_dir, tmp_path / "run")
    assert run_cli("train", "--config", config, "--data-path", tmp_path / "nowhere",
                   "--steps", 1, "--no-progress") == 1
    assert "nowhere: no such folder for dataset 'synthetic'" in capsys.readouterr().err
    bad = tmp_path / "run" / "checkpoints"
    bad.mkdir(parents=True)
    (bad / "step_00000001.pt").write_bytes(b"not a checkpoint")
    assert run_cli("train", "--config", config, "--resume", "--steps", 2, "--no-progress") == 1
    err = capsys.readouterr().err
    assert "step_00000001.pt cannot be read" in err and "corrupt" in err
    assert run_cli("train", "--config", config, "--steps", 2, "--no-progress") == 1
    assert "already holds the checkpoints of a run" in capsys.readouterr().err
    assert run_cli("train", "--config", config, "--set", "model.widht=3") == 1
    assert "unknown setting 'model.widht'" in capsys.readouterr().err
    assert run_cli("train", "--config", config, "--crop", "30x30") == 1
    assert "multiples of 4" in capsys.readouterr().err


@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_mixed_precision_trains_with_finite_losses(data_dir, tmp_path, amp):
    result = train(tiny_config(data_dir, tmp_path / amp, steps=2, amp=amp,
                               checkpoint_activations=True), progress=False)
    assert len(result.losses) == 2 and all(torch.isfinite(torch.tensor(result.losses)))


def test_validation_picks_the_best_checkpoint(data_dir, tmp_path):
    result = train(tiny_config(data_dir, tmp_path / "val", steps=2, ckpt_every=1, val_every=1),
                   progress=False)
    rows = read_csv_log(tmp_path / "val" / "val_log.csv")
    assert [row["step"] for row in rows] == [1, 2]
    best = torch.load(tmp_path / "val" / "checkpoints" / "best.pt", weights_only=True)
    assert best["metric"] == pytest.approx(min(row["abs_rel"] for row in rows))
    assert result.checkpoint.name == "step_00000002.pt"

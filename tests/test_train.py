"""Training: exact resume, non-finite values, lost work, stage 2, and clear errors."""
import pytest
import torch

from cli_helpers import (TINY_MODEL, depth_in_millimetres, run_cli, tiny_config, write_tiny_config,
                         write_tiny_data)
from nassd.cli import build_parser
from nassd.commands.train import config_from_args
from nassd.training.checkpoint import load_checkpoint
from nassd.training.config import TrainConfig
from nassd.training.compact_checkpoint import export_model
from nassd.runtime.logging_utils import read_csv_log
from nassd.training.loop import NonFiniteLossError, train


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_tiny_data(tmp_path_factory.mktemp("tiny_data"))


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
    import nassd.training.loop as train_module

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


def test_stage1_fine_tunes_from_an_exported_model(data_dir, tmp_path):
    first = train(tiny_config(data_dir, tmp_path / "a", steps=2), progress=False)
    exported = export_model(first.checkpoint, tmp_path / "model.pt", "bf16")
    # lr 1e-30: Adam's step (about lr) is below every weight's precision, except for zeros, so the
    # run ends at the exported (bf16-rounded) weights.
    tuned = train(tiny_config(data_dir, tmp_path / "b", steps=1, init_from=str(exported),
                              **{"optim.lr": 1e-30}), progress=False)
    start = torch.load(exported, weights_only=True)["model"]
    end = torch.load(tuned.checkpoint, weights_only=True)
    floats = [k for k, v in start.items() if v.is_floating_point() and "running" not in k]
    assert floats and end["step"] == 1
    for key in floats:
        assert end["model"][key].dtype == torch.float32
        torch.testing.assert_close(end["model"][key], start[key].float(), rtol=0, atol=1e-20)
    fresh = torch.load(first.checkpoint, weights_only=True)["model"]
    assert any(not torch.equal(fresh[k], end["model"][k]) for k in floats)  # bf16 rounding
    with pytest.raises(ValueError, match=r"--init-from .*model does not match"):
        train(tiny_config(data_dir, tmp_path / "c", steps=1, init_from=str(exported),
                          **{"model.feature_base": TINY_MODEL["feature_base"] * 2}),
              progress=False)
    # The command takes the file's model settings where it gives none itself (the stage is its
    # own): fine-tuning needs no --set model.* flags.
    args = build_parser().parse_args(["train", "--init-from", str(exported), "--stage", "1",
                                      "--set", "model.groups=2"])
    model = config_from_args(args).to_dict()["model"]
    saved = load_checkpoint(exported)["config"]["model"]
    assert model["groups"] == 2 != saved["groups"]
    assert model["feature_base"] == TINY_MODEL["feature_base"] != TrainConfig().model.feature_base
    assert {k: v for k, v in model.items() if k != "groups"} == \
        {k: v for k, v in saved.items() if k != "groups"}


def test_train_part_normals_moves_only_nnet(data_dir, tmp_path):
    first = train(tiny_config(data_dir, tmp_path / "a", steps=2), progress=False)
    tuned = train(tiny_config(data_dir, tmp_path / "b", steps=3, init_from=str(first.checkpoint),
                              train_part="normals", **{"optim.lr": 1e-2}), progress=False)
    start = torch.load(first.checkpoint, weights_only=True)["model"]
    end = torch.load(tuned.checkpoint, weights_only=True)["model"]
    nnet = [k for k in start if k.startswith("mvdnet.nnet.")]
    rest = [k for k in start if k not in nnet]
    assert nnet and rest
    # BatchNorm statistics outside NNet stay too (eval mode); NNet's weights move.
    assert all(torch.equal(start[k], end[k]) for k in rest)
    assert any(not torch.equal(start[k], end[k]) for k in nnet)
    args = build_parser().parse_args(["train", "--train-part", "normals"])
    assert config_from_args(args).train_part == "normals"
    with pytest.raises(ValueError, match="train_part=normals trains NNet on a trained"):
        train(tiny_config(data_dir, tmp_path / "c", steps=1, train_part="normals"),
              progress=False)
    with pytest.raises(ValueError, match="train_part must be one of all, normals"):
        tiny_config(data_dir, tmp_path / "d", train_part="depth").validate()
    with pytest.raises(ValueError, match="train_part=normals trains NNet of a stage-1 model"):
        tiny_config(data_dir, tmp_path / "e", train_part="normals",
                    **{"model.stage": 2}).validate()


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
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = train(tiny_config(data_dir, tmp_path / amp, steps=2, amp=amp,
                                   checkpoint_activations=True), progress=False)
    assert len(result.losses) == 2 and all(torch.isfinite(torch.tensor(result.losses)))
    # A step GradScaler skips (fp16's first scales overflow) does not step the schedule either.
    assert not [w for w in caught if "lr_scheduler.step()" in str(w.message)]


def test_validation_picks_the_best_checkpoint(data_dir, tmp_path):
    result = train(tiny_config(data_dir, tmp_path / "val", steps=2, ckpt_every=1, val_every=1),
                   progress=False)
    rows = read_csv_log(tmp_path / "val" / "val_log.csv")
    assert [row["step"] for row in rows] == [1, 2]
    best = torch.load(tmp_path / "val" / "checkpoints" / "best.pt", weights_only=True)
    assert best["metric"] == pytest.approx(min(row["abs_rel"] for row in rows))
    assert result.checkpoint.name == "step_00000002.pt"


def poisoned_loss(train_module, poison, when):
    """NASLoss whose terms are passed through ``poison(terms, output)`` on the calls ``n`` (1, 2,
    ...) where ``when(n)`` holds."""

    class PoisonedLoss(train_module.NASLoss):
        calls = 0

        def forward(self, output, *args, **kwargs):
            terms = super().forward(output, *args, **kwargs)
            PoisonedLoss.calls += 1
            return poison(terms, output) if when(PoisonedLoss.calls) else terms

    return PoisonedLoss


def nan_gradient(terms, output):
    # A finite loss whose gradient is NaN: d sqrt(x)/dx = inf at 0, times 0.
    return {**terms, "total": terms["total"] + 0 * torch.sqrt(output.depth.sum() * 0)}


def weights_are_finite(path) -> bool:
    model = torch.load(path, weights_only=True)["model"]
    return all(torch.isfinite(v).all() for v in model.values() if v.is_floating_point())


def test_no_usable_depth_stops_and_names_the_data_set(data_dir, tmp_path):
    mm = depth_in_millimetres(data_dir, tmp_path / "mm")
    with pytest.raises(ValueError, match=r"'synthetic' at .*mm: none of the first 5 batches "
                                         r"has ground-truth depth.*span \[\d+"):
        train(tiny_config(mm, tmp_path / "run", steps=20, ckpt_every=100), progress=False)
    rows = read_csv_log(tmp_path / "run" / "train_log.csv")
    assert [row["usable_depth"] for row in rows] == [0.0] * 5
    assert not (tmp_path / "run" / "checkpoints").exists()   # nothing trained: nothing saved


def test_skip_nonfinite_skips_a_nan_gradient_and_keeps_the_weights_finite(data_dir, tmp_path,
                                                                         monkeypatch):
    import nassd.training.loop as train_module

    monkeypatch.setattr(train_module, "NASLoss", poisoned_loss(train_module, nan_gradient,
                                                                lambda n: n == 2))
    result = train(tiny_config(data_dir, tmp_path / "skip", steps=4, skip_nonfinite=True),
                   progress=False)
    assert result.skipped == 1 and len(result.losses) == 3
    assert all(torch.isfinite(torch.tensor(result.losses)))
    for path in (tmp_path / "skip" / "checkpoints").iterdir():
        assert weights_are_finite(path), path.name
    assert 0 < read_csv_log(tmp_path / "skip" / "train_log.csv")[0]["usable_depth"] <= 1


def test_consecutive_skips_stop_the_run(data_dir, tmp_path, monkeypatch):
    import nassd.training.loop as train_module

    nan_loss = lambda terms, output: {**terms, "total": terms["total"] * float("nan")}  # noqa: E731
    monkeypatch.setattr(train_module, "NASLoss", poisoned_loss(train_module, nan_loss,
                                                                lambda n: n >= 2))
    with pytest.raises(NonFiniteLossError, match="5 steps in a row skipped"):
        train(tiny_config(data_dir, tmp_path / "run", steps=8, skip_nonfinite=True),
              progress=False)
    # The last step with finite weights was saved on the way out; nothing non-finite ever was.
    for path in (tmp_path / "run" / "checkpoints").iterdir():
        assert weights_are_finite(path), path.name


def test_nonfinite_weights_are_never_saved(data_dir, tmp_path, monkeypatch):
    step = torch.optim.Adam.step

    def poisoning_step(self, *args, **kwargs):
        out = step(self, *args, **kwargs)
        self.param_groups[0]["params"][0].data.fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", poisoning_step)
    with pytest.raises(NonFiniteLossError, match="weights are non-finite at step 1"):
        train(tiny_config(data_dir, tmp_path / "run", steps=2, ckpt_every=1,
                          skip_nonfinite=True), progress=False)
    assert not list((tmp_path / "run" / "checkpoints").glob("*.pt"))


class _ChangedRead(torch.utils.data.Dataset):
    """The training data with its ``n``-th read (counted from 1) replaced by
    ``change(base, index)``."""

    def __init__(self, base, n, change):
        self.base, self.n, self.change, self.reads = base, n, change, 0
        self.samples_with_normals = base.samples_with_normals

    def __len__(self):
        return len(self.base)

    def __getitem__(self, index):
        self.reads += 1
        return self.change(self.base, index) if self.reads == self.n else self.base[index]


def change_read(monkeypatch, n, change):
    """Make the training loop's data set a :class:`_ChangedRead` of the one it builds."""
    import nassd.training.loop as train_module

    build = train_module.build_dataset
    monkeypatch.setattr(train_module, "build_dataset",
                        lambda *args, **kwargs: _ChangedRead(build(*args, **kwargs), n, change))


def test_an_error_in_a_data_file_saves_the_last_step(data_dir, tmp_path, monkeypatch):
    def bad_file(base, index):
        raise ValueError("scene_00000/0001.npy: not a depth map")

    change_read(monkeypatch, 5, bad_file)   # step 3's first sample (batch size 2)
    with pytest.raises(ValueError, match="0001.npy: not a depth map"):
        train(tiny_config(data_dir, tmp_path / "run", steps=5, ckpt_every=100), progress=False)
    monkeypatch.undo()
    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "step_00000002.pt")
    # The same state a checkpoint of an uninterrupted run writes at step 2.
    train(tiny_config(data_dir, tmp_path / "straight", steps=2), progress=False)
    straight = load_checkpoint(tmp_path / "straight" / "checkpoints" / "step_00000002.pt")
    for key, value in straight["model"].items():
        assert torch.equal(saved["model"][key], value), key
    assert torch.equal(saved["rng"]["torch"], straight["rng"]["torch"])


def test_resume_falls_back_past_a_truncated_checkpoint_and_stops_at_the_end(data_dir,
                                                                           tmp_path):
    train(tiny_config(data_dir, tmp_path / "run", steps=2, ckpt_every=1), progress=False)
    newest = tmp_path / "run" / "checkpoints" / "step_00000002.pt"
    newest.write_bytes(newest.read_bytes()[:1000])
    with pytest.warns(UserWarning, match="step_00000002.pt cannot be read.*falling back to "
                                         "step_00000001.pt"):
        resumed = train(tiny_config(data_dir, tmp_path / "run", steps=3), resume="latest",
                        progress=False)
    assert len(resumed.losses) == 2 and resumed.step == 3
    config = (tmp_path / "run" / "config.yaml").read_text()
    with pytest.raises(ValueError, match="step_00000003.pt is at step 3, at or past --steps 2"):
        train(tiny_config(data_dir, tmp_path / "run", steps=2), resume="latest",
              progress=False)
    assert (tmp_path / "run" / "config.yaml").read_text() == config


def test_workers_do_not_change_the_data(data_dir):
    from nassd.data.datasets import AugmentedDataset, SampleStream, build_dataset

    # Upscaling crops: torch's bilinear resampling rounds by thread count.
    dataset = AugmentedDataset(build_dataset("synthetic", data_dir), seed=0, crop=(32, 32),
                               scale_range=(1.0, 2.0))
    batches = {}
    for workers in (0, 2):
        loader = torch.utils.data.DataLoader(dataset, batch_size=2, num_workers=workers,
                                             sampler=SampleStream(len(dataset), seed=0))
        stream = iter(loader)
        batches[workers] = [next(stream) for _ in range(3)]
    for one, other in zip(batches[0], batches[2]):
        for key in one:
            assert torch.equal(one[key], other[key]), key


def test_channels_last_is_the_cpu_default_and_a_switch(data_dir, tmp_path):
    import torch.nn as nn
    from nassd.training.loop import build_model

    def layouts(config, device):
        return {m.weight.is_contiguous(memory_format=torch.channels_last_3d)
                for m in build_model(config, device).modules() if isinstance(m, nn.Conv3d)}

    config = tiny_config(data_dir, tmp_path)
    assert config.channels_last is None and layouts(config, "cpu") == {True}
    assert layouts(tiny_config(data_dir, tmp_path, channels_last=False), "cpu") == {False}
    assert not config.channels_last_on("cuda") and config.channels_last_on("cpu")


def test_cudnn_benchmark_is_the_gpu_default_and_a_switch(data_dir, tmp_path):
    from nassd.cli import build_parser
    from nassd.commands.train import config_from_args

    config = tiny_config(data_dir, tmp_path)
    assert config.cudnn_benchmark_on("cuda") and not config.cudnn_benchmark_on("cpu")
    off = tiny_config(data_dir, tmp_path, cudnn_benchmark=False)
    assert not off.cudnn_benchmark_on("cuda")
    parser = build_parser()
    for flag, expected in (([], None), (["--no-cudnn-benchmark"], False),
                           (["--cudnn-benchmark"], True)):
        args = parser.parse_args(["train", "--data-path", str(data_dir), *flag])
        assert config_from_args(args).cudnn_benchmark is expected


def test_a_skipped_step_leaves_every_buffer_as_it_was(data_dir, tmp_path, monkeypatch):
    def nan_image(base, index):
        sample = base[index]
        return {**sample, "ref_image": torch.full_like(sample["ref_image"], float("nan"))}

    # One sample of step 2 (batch size 2: reads 3 and 4) has a NaN image: its forward pass
    # turns BatchNorm's running statistics to NaN before the loss is seen.
    change_read(monkeypatch, 3, nan_image)
    run = tmp_path / "run"
    result = train(tiny_config(data_dir, run, steps=3, ckpt_every=1, skip_nonfinite=True,
                               keep_last=3), progress=False)
    assert result.skipped == 1 and len(result.losses) == 2 and result.step == 3
    before = load_checkpoint(run / "checkpoints" / "step_00000001.pt")["model"]
    after = load_checkpoint(run / "checkpoints" / "step_00000002.pt")["model"]
    buffers = [name for name in before if "running_" in name or "num_batches" in name]
    assert buffers
    for name, value in before.items():   # the buffers and the weights alike
        assert torch.equal(after[name], value), name
    final = load_checkpoint(run / "checkpoints" / "step_00000003.pt")["model"]
    assert not all(torch.equal(final[name], before[name]) for name in buffers)  # step 3 trained


def test_a_resumed_run_saves_the_rng_states_of_an_uninterrupted_one(data_dir, tmp_path):
    train(tiny_config(data_dir, tmp_path / "straight", steps=4), progress=False)
    train(tiny_config(data_dir, tmp_path / "resumed", steps=2), progress=False)
    torch.manual_seed(1234)  # a fresh process would have other RNG states: they are restored
    train(tiny_config(data_dir, tmp_path / "resumed", steps=4), resume="latest", progress=False)
    straight, resumed = (load_checkpoint(tmp_path / run / "checkpoints" / "step_00000004.pt")
                         for run in ("straight", "resumed"))
    for name, value in straight["model"].items():
        assert torch.equal(resumed["model"][name], value), name
    a, b = straight["rng"], resumed["rng"]
    assert sorted(a) == sorted(b)
    assert torch.equal(a["torch"], b["torch"])
    assert a["python"] == b["python"]
    assert {k: v for k, v in a["numpy"].items() if k != "keys"} == \
        {k: v for k, v in b["numpy"].items() if k != "keys"}
    assert torch.equal(a["numpy"]["keys"], b["numpy"]["keys"])
    if "cuda" in a:
        assert all(torch.equal(x, y) for x, y in zip(a["cuda"], b["cuda"]))

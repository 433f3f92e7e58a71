"""nassd.memory_plan: the traced peak of live tensors, and the checkpointing choice from it."""
import torch

from cli_helpers import tiny_config
from nassd.memory_plan import (MARGIN, PER_PARAMETER, RESERVE, LiveStorages, plan_checkpointing,
                               traced_step_peak)
from nassd.models import NASModel


def test_live_storages_peak_counts_only_what_is_alive_together():
    live = LiveStorages()
    with live:
        a = torch.empty(1000)            # 4000 bytes
        b = torch.empty(2000)            # + 8000 -> 12000, the peak
        del a
        c = torch.empty(500)             # 8000 + 2000: below the peak
        view = b[:10]                    # a view makes no storage
        del b                            # the view keeps b's storage alive
        d = torch.empty(1)               # 8000 + 2000 + 4
    live.update()
    assert live.peak == 12000
    assert live.bytes == 8000 + 2000 + 4
    del view, c, d
    live.update()
    assert live.bytes == 0


def test_live_storages_leave_out_the_storages_that_existed_before():
    inputs = torch.empty(1000)
    live = LiveStorages(existing=[inputs])
    with live:
        view = inputs[1:]                # a view of an input: not the step's memory
        made = view * 2                  # 999 floats
    live.update()
    assert live.peak == live.bytes == 999 * 4
    del view, made


def test_traced_peak_grows_with_the_crop_and_shrinks_under_checkpointing(tmp_path):
    small = tiny_config(tmp_path, tmp_path, **{"data.crop": [32, 32]})
    large = tiny_config(tmp_path, tmp_path, **{"data.crop": [64, 64]})
    plain = traced_step_peak(small, checkpoint=False, efficient=False)
    assert traced_step_peak(large, checkpoint=False, efficient=False) > 3 * plain
    assert traced_step_peak(small, checkpoint=True, efficient=False) < plain


def test_traced_size_is_the_crop_unless_given(tmp_path):
    cropped = tiny_config(tmp_path, tmp_path, **{"data.crop": [32, 32]})
    uncropped = tiny_config(tmp_path, tmp_path, **{"data.crop": None})
    assert (traced_step_peak(uncropped, False, True, size=(32, 32))
            == traced_step_peak(cropped, False, True))


def test_plan_keeps_checkpointing_off_only_where_the_step_fits(tmp_path):
    config = tiny_config(tmp_path, tmp_path)
    peak = traced_step_peak(config, checkpoint=False, efficient=True)
    parameters = sum(p.numel() for p in NASModel.build(**config.model.build_kwargs()).parameters())
    needed = MARGIN * peak + PER_PARAMETER * parameters + RESERVE
    device = torch.device("cuda")   # only named: free_bytes is given, nothing runs there
    fits = plan_checkpointing(config, device, True, free_bytes=int(needed) + 1)
    assert not fits.checkpoint and fits.reason.startswith("off")
    short = plan_checkpointing(config, device, True, free_bytes=int(needed) - 2**20)
    assert short.checkpoint and short.reason.startswith("on")


def test_plan_keeps_checkpointing_on_when_the_step_cannot_be_traced(tmp_path):
    config = tiny_config(tmp_path, tmp_path, **{"data.crop": [30, 30]})  # not a multiple of 4
    plan = plan_checkpointing(config, torch.device("cuda"), True, free_bytes=2**40)
    assert plan.checkpoint and "could not be traced" in plan.reason


def test_trainer_plans_on_cuda_only_and_traces_the_samples_own_size(tmp_path, monkeypatch,
                                                                    capsys):
    from types import SimpleNamespace

    from nassd import train as train_module
    from nassd.distributed import DistContext
    from nassd.memory_plan import Plan

    asked = []

    def plan(config, device, efficient, size=None):
        asked.append(size)
        return Plan(False, "off: stand-in")

    monkeypatch.setattr(train_module, "plan_checkpointing", plan)
    image = {"ref_image": torch.zeros(3, 50, 70)}
    trainer = SimpleNamespace(device=torch.device("cuda"), context=DistContext(), base=[image],
                              config=tiny_config(tmp_path, tmp_path, **{"data.crop": None}))
    assert train_module._Trainer._checkpointing(trainer) is False
    assert asked == [(48, 68)] and "activation checkpointing off: stand-in" in capsys.readouterr().out
    trainer.config = tiny_config(tmp_path, tmp_path, **{"data.crop": [32, 40]})
    train_module._Trainer._checkpointing(trainer)
    assert asked[-1] == (32, 40)
    # Set in the configuration, or off the GPU: no plan, the configuration decides.
    trainer.config = tiny_config(tmp_path, tmp_path, checkpoint_activations=True)
    assert train_module._Trainer._checkpointing(trainer) is None
    trainer.device, trainer.config = torch.device("cpu"), tiny_config(tmp_path, tmp_path)
    assert train_module._Trainer._checkpointing(trainer) is None and len(asked) == 2

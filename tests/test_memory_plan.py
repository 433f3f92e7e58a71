"""nassd.training.memory_plan: the traced peak of live tensors, and the checkpointing choice from it."""
import torch

import nassd_ext
from cli_helpers import tiny_config
from nassd.training import memory_plan
from nassd.training.memory_plan import (MARGIN, PER_PARAMETER, RESERVE, LiveStorages,
                                        plan_checkpointing, slice_net_working_set,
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

    from nassd.training import loop as train_module
    from nassd.runtime.distributed import DistContext
    from nassd.training.memory_plan import Plan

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


def _slice_net_inputs(seed, B=1, C=5, S=7, H=6, W=9, widths=(8, 12, 3), shared=2):
    g = torch.Generator().manual_seed(seed)
    weights, cin = [], C + shared
    for c in widths:
        weights.append(torch.randn(c, cin, 3, 3, generator=g))
        cin = c
    volume = torch.randn(B, C, S, H, W, generator=g)
    shared_map = torch.randn(B, shared, H, W, generator=g) if shared else None
    return volume, weights, shared_map


def test_slice_net_working_set_by_the_layers_equation(fresh_seed):
    volume, weights, shared = _slice_net_inputs(fresh_seed)
    unit = 1 * 3 * 6 * 9 * 4                      # a chunk of 3 slices, one float32 channel
    # c = (7, 8, 12, 3): forward max(2*7, 7+16, 8+24, 12+6) = 32; backward, layer 1:
    # 7+8+12 + 2*12 + 8 = 59 (layer 0: 7+8 + 16 + 7 = 38, layer 2: 30 + 6 + 12 = 48).
    assert slice_net_working_set(volume, weights, shared, 3, backward=False) == 32 * unit
    assert slice_net_working_set(volume, weights, shared, 3, backward=True) == 59 * unit
    # a chunk larger than the volume is the volume's S slices
    assert slice_net_working_set(volume, weights, None, 50, backward=False) == (
        slice_net_working_set(volume, weights, None, 7, backward=False))


def test_live_storages_count_the_fused_slice_net_working_set(fresh_seed, monkeypatch):
    def peak():
        volume, weights, shared = _slice_net_inputs(fresh_seed)
        volume.requires_grad_(True)
        live = LiveStorages(existing=[volume, shared, *weights])
        with live:
            out = nassd_ext.slice_net(volume, weights, [1, 2, 1], shared=shared, chunk=3)
            out.sum().backward()
        return live.peak, slice_net_working_set(volume, weights, shared, 3, backward=True)

    counted, working = peak()
    # the backward's working set comes on top of at least the volume's gradient, live with it
    assert counted >= working + 1 * 5 * 7 * 6 * 9 * 4
    monkeypatch.setattr(memory_plan, "op_working_set", lambda *args: 0)
    assert peak()[0] <= counted - working

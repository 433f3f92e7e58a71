"""nassd.models.lean.sweep against DPSNet's plain first block over the authors' volume:
``dres0(plane_sweep_volume(...))`` with the reference ops.

Outputs, the features' and every parameter's gradient and the BatchNorm state, in float64,
concat and correlation, train and eval mode, the backward in chunks of 2 planes and whole;
float64 gradcheck.
"""
import copy

import pytest
import torch

import nassd_ext
from conftest import noncontiguous
from model_helpers import assert_as_close_as, randomise_batch_norms
from nassd.models.lean import chunked
from nassd.models.cost_volume import CostAggregation
from nassd.models.lean.sweep import sweep_block
from nassd.models.lean.split_conv import sweep_conv3d
from nassd_ext import reference
from test_plane_sweep_volume import make_case


def _dres0(cost_mode, C, groups, seed, train):
    torch.manual_seed(seed)
    block = CostAggregation(C, 4, cost_mode=cost_mode, groups=groups).dres0
    return randomise_batch_norms(block).double().train(train)


def _run(fn, block, ref, src, grad):
    ref, src = (t.detach().requires_grad_(True) for t in (ref, src))
    out = fn(block, ref, src)
    grads = torch.autograd.grad(out, [ref, src, *block.parameters()], grad)
    return out.detach(), grads


@pytest.mark.parametrize("chunks", ["chunks", "whole"])
@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("cost_mode", ["concat", "correlation"])
def test_sweep_block_is_the_plain_block(device, fresh_seed, cost_mode, train, chunks,
                                        monkeypatch):
    if chunks == "chunks":
        monkeypatch.setattr(chunked, "CHUNK_ELEMENTS", 1)
    C, groups = 4, 2
    ref, src, K, _, T, depths = make_case(fresh_seed, B=2, C=C, H=5, W=7, Hs=6, Ws=8, D=7,
                                          device=device, dtype=torch.float64)
    ref, src = noncontiguous(ref), noncontiguous(src)
    plain = _dres0(cost_mode, C, groups, fresh_seed, train).to(device)
    lean = copy.deepcopy(plain)
    grad = torch.randn(2, 4, 7, 5, 7, generator=torch.Generator().manual_seed(fresh_seed),
                       dtype=torch.float64).to(device)

    def authors(block, r, s):
        return block(reference.plane_sweep_volume(r, s, K, K, T, depths, mode=cost_mode,
                                                  groups=groups))

    def efficient(block, r, s):
        return sweep_block(block, nassd_ext, cost_mode, groups, r, s, K, T, depths,
                           torch.float64)

    out, grads = _run(authors, plain, ref, src, grad)
    got, got_grads = _run(efficient, lean, ref, src, grad)
    torch.testing.assert_close(got, out, atol=1e-10, rtol=1e-9)
    names = ["ref", "src"] + [n for n, _ in plain.named_parameters()]
    for name, a, b in zip(names, got_grads, grads):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-8, msg=name)
    for (name, a), b in zip(lean.state_dict().items(), plain.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10, msg=name)


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("cost_mode", ["concat", "correlation"])
def test_sweep_block_computes_its_output_again(device, fresh_seed, cost_mode, train,
                                               monkeypatch):
    monkeypatch.setattr(chunked, "CHUNK_ELEMENTS", 1)
    ref, src, K, _, T, depths = make_case(fresh_seed, B=2, C=4, H=5, W=7, Hs=6, Ws=8, D=7,
                                          device=device, dtype=torch.float64)
    block = _dres0(cost_mode, 4, 2, fresh_seed, train).to(device)
    out, again = sweep_block(block, nassd_ext, cost_mode, 2, ref, src, K, T, depths,
                             torch.float64, again=True)
    state = copy.deepcopy(block.state_dict())
    # The forward's BatchNorm statistics, not new ones; the running statistics untouched.
    torch.testing.assert_close(again(), out, atol=1e-12, rtol=1e-10)
    for name, value in block.state_dict().items():
        torch.testing.assert_close(value, state[name], atol=0, rtol=0, msg=name)


def test_sweep_block_gradcheck(fresh_seed):
    ref, src, K, _, T, depths = make_case(fresh_seed, B=1, C=2, H=3, W=4, Hs=3, Ws=4, D=4,
                                          dtype=torch.float64)
    block = _dres0("concat", 2, 1, fresh_seed, train=True)
    ref, src = ref.requires_grad_(True), src.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda r, s: sweep_block(block, nassd_ext, "concat", 1, r, s, K, T, depths,
                                 torch.float64), (ref, src))


@pytest.mark.parametrize("cost_mode", ["concat", "correlation"])
def test_sweep_block_under_bf16_autocast_is_as_close_as_the_plain_block(fresh_seed, cost_mode):
    ref, src, K, _, T, depths = make_case(fresh_seed, B=2, C=8, H=8, W=10, Hs=8, Ws=10, D=8,
                                          dtype=torch.float64)
    base = _dres0(cost_mode, 8, 2, fresh_seed, train=True)
    grad = torch.randn(2, 4, 8, 8, 10, generator=torch.Generator().manual_seed(fresh_seed),
                       dtype=torch.float64)

    def plain(m, r, s):  # the layers the node replaces: the split first convolution, autograd
        if cost_mode == "correlation":
            return m(nassd_ext.plane_sweep_volume(r, s, K, K, T, depths, mode=cost_mode,
                                                  groups=2))
        warped = nassd_ext.plane_sweep_volume(r, s, K, K, T, depths, mode="warp")
        x = m[0][1](sweep_conv3d(m[0][0].weight, r.to(warped.dtype), warped))
        return m[3](m[2](m[1](x)))

    truth = _run(plain, copy.deepcopy(base), ref, src, grad)
    K, T, depths = K.float(), T.float(), depths.float()
    runs = {}
    for name, fn in (("plain", plain),
                     ("lean", lambda m, r, s: sweep_block(m, nassd_ext, cost_mode, 2, r, s, K, T,
                                                          depths, torch.bfloat16))):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            runs[name] = _run(fn, copy.deepcopy(base).float(), ref.float(), src.float(),
                              grad.float())
    assert_as_close_as(runs["lean"], runs["plain"], truth)

"""nassd.models.lean.layers against DPSNet's plain residual blocks and cost head.

Outputs, the input's and every parameter's gradient, and the BatchNorm state (running
statistics and the batch counter), in train and eval mode and with BatchNorm's cumulative
average (momentum None); float64 gradcheck; bf16 autocast against the plain blocks under
autocast; and the volumes the backward keeps alive, counted on fake tensors.
"""
import copy

import pytest
import torch
import torch.nn as nn
from torch.multiprocessing.reductions import StorageWeakRef
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from conftest import noncontiguous
from model_helpers import randomise_batch_norms
from nassd.models.lean import chunked
from nassd.models.cost_volume import CostAggregation, _block
from nassd.models.lean.layers import cost_head, residual_chain


def make_blocks(C, n, seed, momentum=0.1):
    torch.manual_seed(seed)
    return randomise_batch_norms(nn.ModuleList(_block(C, C, relu_out=False) for _ in range(n)),
                                  momentum)


def plain_chain(blocks, x):
    for block in blocks:
        x = block(x) + x
    return x


def run(fn, blocks, x, grad):
    x = x.detach().requires_grad_(True)
    y = fn(blocks, x)
    (gx, *gp) = torch.autograd.grad(y, [x, *blocks.parameters()], grad)
    return y.detach(), gx, gp


@pytest.fixture(params=["chunks", "whole"])
def chunking(request, monkeypatch):
    """The backward in chunks of 2 planes (as at scale) or of the whole volume."""
    if request.param == "chunks":
        monkeypatch.setattr(chunked, "CHUNK_ELEMENTS", 1)
    return request.param


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("momentum", [0.1, None], ids=["momentum", "cumulative"])
def test_chain_is_the_plain_blocks(device, fresh_seed, train, momentum, chunking):
    g = torch.Generator().manual_seed(fresh_seed)
    B, C, D, h, w = 2, 3, 5, 4, 6
    x = noncontiguous(torch.randn(B, C, D, h, w, generator=g, dtype=torch.float64).to(device))
    grad = torch.randn(B, C, D, h, w, generator=g, dtype=torch.float64).to(device)
    plain = make_blocks(C, 3, fresh_seed, momentum).double().to(device).train(train)
    chain = copy.deepcopy(plain)
    expected = run(plain_chain, plain, x, grad)
    got = run(lambda b, t: residual_chain(b, t, torch.float64), chain, x, grad)
    for a, b, name in zip(got[:2], expected[:2], ("output", "input gradient")):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9, msg=name)
    for (name, _), a, b in zip(plain.named_parameters(), got[2], expected[2]):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9, msg=name)
    # The running statistics move once per forward, as the plain blocks' do.
    for (name, a), b in zip(chain.state_dict().items(), plain.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10, msg=name)


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
def test_chain_with_its_input_computed_again_keeps_no_volume(device, fresh_seed, train, chunking):
    g = torch.Generator().manual_seed(fresh_seed)
    B, C, D, h, w = 2, 3, 5, 4, 6
    x = noncontiguous(torch.randn(B, C, D, h, w, generator=g, dtype=torch.float64).to(device))
    grad = torch.randn(B, C, D, h, w, generator=g, dtype=torch.float64).to(device)
    plain = make_blocks(C, 3, fresh_seed).double().to(device).train(train)
    chain = copy.deepcopy(plain)
    calls, saved = [], []

    def again():
        calls.append(1)
        return x.detach().clone()

    def pack(t):
        saved.append(t.numel())
        return t

    expected = run(plain_chain, plain, x, grad)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        got = run(lambda b, t: residual_chain(b, t, torch.float64, again), chain, x, grad)
    assert saved and max(saved) < x.numel()  # parameters and statistics only
    assert len(calls) == 3  # once per block's backward
    for a, b in zip([got[0], got[1], *got[2]], [expected[0], expected[1], *expected[2]]):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)
    for (name, a), b in zip(chain.state_dict().items(), plain.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10, msg=name)


def test_chain_names_a_block_it_cannot_run():
    blocks = make_blocks(3, 2, 0)
    with pytest.raises(ValueError, match="block 0 must be 3x3x3 convolutions from 4 to 4"):
        residual_chain(blocks, torch.randn(1, 4, 3, 3, 3), torch.float32)


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
def test_cost_head_is_the_plain_classify(device, fresh_seed, train, chunking):
    g = torch.Generator().manual_seed(fresh_seed)
    B, C, D, h, w = 2, 3, 5, 4, 6
    torch.manual_seed(fresh_seed)
    plain = randomise_batch_norms(CostAggregation(2, C).classify, 0.1)
    plain = plain.double().to(device).train(train)
    lean = copy.deepcopy(plain)
    x = noncontiguous(torch.randn(B, C, D, h, w, generator=g, dtype=torch.float64).to(device))
    grad = torch.randn(B, 1, D, h, w, generator=g, dtype=torch.float64).to(device)
    expected = run(lambda m, t: m(t), plain, x, grad)
    got = run(lambda m, t: cost_head(m, t, torch.float64), lean, x, grad)
    assert got[0].shape == (B, 1, D, h, w)
    for a, b in zip([got[0], got[1], *got[2]], [expected[0], expected[1], *expected[2]]):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)
    for (name, a), b in zip(lean.state_dict().items(), plain.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10, msg=name)
    x = x.detach().requires_grad_(True)
    # On CUDA, cuDNN's conv3d backward sums in no fixed order: two backward passes may differ
    # in the last bits, so reentrancy is held to a float64 rounding tolerance there.
    nondet_tol = 1e-12 if x.is_cuda else 0.0
    assert torch.autograd.gradcheck(lambda t: cost_head(lean, t, torch.float64), (x,),
                                    nondet_tol=nondet_tol)


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
def test_chain_gradcheck(fresh_seed, train, chunking):
    # The parameters' gradients are held to the plain blocks' above; here the input's, against
    # finite differences (train mode's output reads batch statistics only, so the running
    # statistics moving between evaluations change nothing).
    blocks = make_blocks(2, 2, fresh_seed).double().train(train)
    x = torch.randn(1, 2, 3, 3, 4, generator=torch.Generator().manual_seed(fresh_seed),
                    dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: residual_chain(blocks, t, torch.float64), (x,))


def test_chain_under_bf16_autocast_follows_the_plain_blocks(fresh_seed):
    g = torch.Generator().manual_seed(fresh_seed)
    x = torch.randn(1, 8, 6, 8, 10, generator=g)
    grad = torch.randn(1, 8, 6, 8, 10, generator=g)
    plain = make_blocks(8, 2, fresh_seed).train()
    chain = copy.deepcopy(plain)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        expected = run(plain_chain, plain, x.bfloat16(), grad.bfloat16())
        got = run(lambda b, t: residual_chain(b, t, torch.bfloat16), chain, x.bfloat16(),
                  grad.bfloat16())
    assert got[0].dtype == expected[0].dtype == torch.bfloat16
    for a, b in zip([got[0], got[1], *got[2]], [expected[0], expected[1], *expected[2]]):
        assert a.dtype == b.dtype and a.shape == b.shape
        scale = b.float().abs().max().item() or 1.0
        torch.testing.assert_close(a.float() / scale, b.float() / scale, atol=3e-2, rtol=0)


class _LiveVolumes(TorchDispatchMode):
    """Peak number of live storages of at least ``size`` bytes (weak references), not counting
    those of the tensors in ``before`` (allocated earlier)."""

    def __init__(self, size, before=()):
        super().__init__()
        self.size, self.live, self.peak = size, {}, 0
        self.before = {t.untyped_storage()._cdata for t in before}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_leaves(out):
            if (isinstance(t, torch.Tensor) and t.untyped_storage().nbytes() >= self.size
                    and t.untyped_storage()._cdata not in self.before):
                self.live[t.untyped_storage()._cdata] = StorageWeakRef(t.untyped_storage())
        self.live = {k: r for k, r in self.live.items() if not r.expired()}
        self.peak = max(self.peak, len(self.live))
        return out


def test_chain_backward_keeps_fewer_volumes_than_nested_checkpoints(monkeypatch):
    from torch._subclasses.fake_tensor import FakeTensorMode
    from nassd.models.backend import checkpointed

    # Chunks of 2 of the 6 planes: a chunk's temporaries are smaller than a volume, as at scale.
    monkeypatch.setattr(chunked, "CHUNK_ELEMENTS", 1)

    def nested(blocks, x0, i):  # the nested segments the chain replaces
        if i == 0:
            return x0

        def body(t):
            y = nested(blocks, t, i - 1)
            return blocks[i - 1](y) + y
        return checkpointed(True, blocks[:i], body, x0)

    shape, peaks = (1, 4, 6, 8, 10), {}
    with FakeTensorMode():
        for name, fn in (("chain", lambda b, t: residual_chain(b, t, torch.float32)),
                         ("nested", lambda b, t: nested(b, t, len(b)))):
            blocks = make_blocks(4, 4, 0).train()
            x0 = torch.randn(shape).requires_grad_(True)
            grad = torch.randn(shape)
            counter = _LiveVolumes(x0.numel() * 4, before=(x0, grad))
            y = fn(blocks, x0)
            with counter:  # backward: x0, grad and what the backward allocates
                torch.autograd.grad(y, [x0, *blocks.parameters()], grad)
            peaks[name] = counter.peak
    # Allocated by the backward and alive together, besides x0 and the chain's output gradient
    # (allocated before): a middle block's recomputed input, the gradient arriving from the
    # block above it and two working volumes -- five with x0 -- against seven (eight).
    assert peaks["chain"] <= 4 < peaks["nested"], peaks

"""nassd.models.lean.stem against NNet's plain stem: ``pools[0](wc0([coords; parts]))``.

Outputs, every part's and parameter's gradient and the BatchNorm state, in float64, train and
eval mode, chunks of 1, 2 and 3 planes and one chunk, an odd number of planes (the pool's last
plane unused), non-contiguous parts of different widths; float64 gradcheck.
"""
import copy

import pytest
import torch

from conftest import noncontiguous
from model_helpers import assert_as_close_as, randomise_batch_norms
from nassd.models.cost_volume import voxel_coordinate_factors, voxel_coordinates
from nassd.models.lean.stem import nnet_stem
from nassd.models.nnet import NormalHead
from nassd.models.lean.split_conv import coordinate_conv3d, split_conv3d


def _head(C, seed, train, momentum=0.1):
    torch.manual_seed(seed)
    head = NormalHead(C, channels=4, widths=(4,), dilations=(1, 1), ops="reference")
    return randomise_batch_norms(head, momentum).double().train(train)


def _inputs(seed, widths, D, h, w, device):
    g = torch.Generator().manual_seed(seed)
    B = 2
    parts = [noncontiguous(torch.randn(B, c, D, h, w, generator=g, dtype=torch.float64)
                           .to(device)) for c in widths]
    depths = (torch.rand(B, D, generator=g, dtype=torch.float64) * 4 + 0.5).to(device)
    depths[1, 0] = float("inf")  # a plane at infinity: w = 0
    K = torch.tensor([[5.0, 0, 3.2], [0, 6.0, 2.1], [0, 0, 1]], dtype=torch.float64)
    return parts, depths, K.expand(B, 3, 3).to(device)


def _plain(head, parts, depths, K):
    h, w = parts[0].shape[-2:]
    coords = voxel_coordinates(depths, K, h, w, dtype=torch.float64)
    return head.pools[0](head.wc0(torch.cat([coords] + list(parts), 1)))


def _lean(head, parts, depths, K, planes):
    h, w = parts[0].shape[-2:]
    factors = voxel_coordinate_factors(depths, K, h, w, dtype=torch.float64)
    return nnet_stem(head, parts, *factors, torch.float64, planes)


def _run(fn, head, parts, grad):
    parts = [p.detach().requires_grad_(True) for p in parts]
    out = fn(head, parts)
    grads = torch.autograd.grad(out, parts + list(head.parameters()), grad, allow_unused=True)
    return out.detach(), grads


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("planes", [1, 2, 3, None])
@pytest.mark.parametrize("widths", [(3, 2), (4, 4)], ids=["narrow", "C_to_C"])
def test_stem_is_the_plain_layers(device, fresh_seed, train, planes, widths):
    # C_to_C: the parts have the stem's width, as in MVDNet, and the last one's gradient is
    # written over dL/dy1's buffer.
    D, h, w = 9, 4, 5
    plain = _head(sum(widths), fresh_seed, train).to(device)
    lean = copy.deepcopy(plain)
    parts, depths, K = _inputs(fresh_seed, widths, D, h, w, device)
    grad = torch.randn(2, 4, D // 2, h, w, generator=torch.Generator().manual_seed(fresh_seed),
                       dtype=torch.float64).to(device)
    out, grads = _run(lambda m, ps: _plain(m, ps, depths, K), plain, parts, grad)
    got, got_grads = _run(lambda m, ps: _lean(m, ps, depths, K, planes), lean, parts, grad)
    torch.testing.assert_close(got, out, atol=1e-10, rtol=1e-9)
    names = [f"part {i}" for i in range(len(parts))] + [n for n, _ in plain.named_parameters()]
    for name, a, b in zip(names, got_grads, grads):
        if b is None:  # parameters outside the stem (the slice network)
            assert a is None, name
            continue
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9, msg=name)
    for (name, a), b in zip(lean.state_dict().items(), plain.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10, msg=name)


def test_stem_gradcheck(fresh_seed):
    head = _head(3, fresh_seed, train=True, momentum=None)
    parts, depths, K = _inputs(fresh_seed, (2, 1), 8, 3, 4, "cpu")
    parts = [p.detach().requires_grad_(True) for p in parts]
    # fast_mode: the Jacobian against random vectors (one backward per output vector, not per
    # element); the full per-element Jacobian of three BatchNorms took 16 s here
    assert torch.autograd.gradcheck(lambda *ps: _lean(head, ps, depths, K, 3), parts,
                                    fast_mode=True)


def test_stem_names_a_layer_it_cannot_run():
    head = _head(3, 0, train=True)
    head.pools[0][0][0].stride = (1, 1, 1)
    parts, depths, K = _inputs(0, (3,), 8, 3, 4, "cpu")
    with pytest.raises(ValueError, match="first pool must be a"):
        _lean(head, parts, depths, K, None)


def test_stem_under_bf16_autocast_is_as_close_as_the_plain_layers(fresh_seed):
    # bf16 rounding through three BatchNorms is far from float64 at test sizes: the node's
    # outputs and gradients must be of the right dtypes and no farther from the float64
    # function than the layers it replaces (the split first convolution, autograd) under the
    # same autocast.
    widths, D, h, w = (6, 4), 8, 8, 10
    base = _head(sum(widths), fresh_seed, train=True)
    parts, depths, K = _inputs(fresh_seed, widths, D, h, w, "cpu")
    grad = torch.randn(2, 4, D // 2, h, w, generator=torch.Generator().manual_seed(fresh_seed),
                       dtype=torch.float64)
    truth = _run(lambda m, ps: _plain(m, ps, depths, K), copy.deepcopy(base), parts, grad)
    depths, K = depths.float(), K.float()
    factors = voxel_coordinate_factors(depths, K, h, w, dtype=torch.float32)

    def plain(m, ps):
        conv, bn = m.wc0[0]
        x = coordinate_conv3d(split_conv3d(conv.weight[:, 3:], ps), conv.weight[:, :3], *factors)
        return m.pools[0](m.wc0[2:](m.wc0[1](bn(x))))

    runs = {}
    for name, fn in (("plain", plain),
                     ("lean", lambda m, ps: nnet_stem(m, ps, *factors, torch.bfloat16, 3))):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            runs[name] = _run(fn, copy.deepcopy(base).float(), [p.float() for p in parts],
                              grad.float())
    assert_as_close_as(runs["lean"], runs["plain"], truth)

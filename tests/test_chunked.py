"""nassd.models.lean.chunked: the depth-chunked backward pieces against autograd of the plain layers.

Every piece is run with several chunk sizes (one plane's chunk excluded where the op needs two),
on odd sizes and non-contiguous inputs, in float64, train and eval mode.
"""
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from conftest import noncontiguous
from model_helpers import randomise_batch_norms
from nassd.models.lean import chunked
from nassd.models.lean.chunked import (ONEDNN_MIN_NCDH, ChunkedBN, chunk_planes, halo, input_grad_,
                                       pool_chunk_planes, weight_grad)


def _rand(g, *shape, device):
    return torch.randn(*shape, generator=g, dtype=torch.float64).to(device)


def _bn(C, seed, train, device):
    torch.manual_seed(seed)
    return randomise_batch_norms(nn.BatchNorm3d(C)).double().to(device).train(train)


@pytest.mark.parametrize("step", [1, 2, 3, 7])
def test_input_grad_is_the_convolutions_input_gradient(device, fresh_seed, step):
    g = torch.Generator().manual_seed(fresh_seed)
    B, C, D, h, w = 2, 3, 7, 5, 6
    x = _rand(g, B, C, D, h, w, device=device).requires_grad_(True)
    weight = _rand(g, C, C, 3, 3, 3, device=device)
    grad = _rand(g, B, C, D, h, w, device=device)
    expected, = torch.autograd.grad(F.conv3d(x, weight, padding=1), x, grad)
    buffer = grad.clone()
    got = input_grad_(buffer, weight, step)
    assert got.data_ptr() == buffer.data_ptr()
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=1e-10)


def test_input_grad_needs_a_square_weight():
    with pytest.raises(ValueError, match="map C to C channels"):
        input_grad_(torch.zeros(1, 2, 3, 3, 3), torch.zeros(2, 3, 3, 3, 3), 2)


@pytest.mark.parametrize("step", [1, 2, 5])
def test_weight_grad_over_halo_chunks(device, fresh_seed, step):
    g = torch.Generator().manual_seed(fresh_seed)
    x = noncontiguous(_rand(g, 2, 3, 5, 4, 7, device=device))
    weight = _rand(g, 4, 3, 3, 3, 3, device=device).requires_grad_(True)
    grad = _rand(g, 2, 4, 5, 4, 7, device=device)
    expected, = torch.autograd.grad(F.conv3d(x, weight, padding=1), weight, grad)
    got = weight_grad(grad, lambda a, b: halo(x, a, b), weight.detach(), step)
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("relu", [True, False], ids=["relu", "plain"])
@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("step", [1, 2, 4])
def test_chunked_bn_is_batchnorm(device, fresh_seed, relu, train, step):
    g = torch.Generator().manual_seed(fresh_seed)
    B, C, D, h, w = 2, 3, 5, 4, 3
    bn = _bn(C, fresh_seed, train, device)
    y = _rand(g, B, C, D, h, w, device=device).requires_grad_(True)
    grad = _rand(g, B, C, D, h, w, device=device)
    state = {k: v.clone() for k, v in bn.state_dict().items()}
    z = bn(y)
    z = z.relu() if relu else z
    expected = torch.autograd.grad(z, [y, bn.weight, bn.bias], grad)
    bn.load_state_dict(state)  # the statistics the forward used
    if train:
        mean = y.detach().mean((0, 2, 3, 4))
        invstd = (y.detach().var((0, 2, 3, 4), unbiased=False) + bn.eps).rsqrt()
    else:
        mean = invstd = None
    norm = ChunkedBN(bn, bn.weight.detach(), bn.bias.detach(), mean, invstd, torch.float64,
                     relu=relu)
    torch.testing.assert_close(norm.apply_(y.detach().clone(), step), z.detach(),
                               atol=1e-12, rtol=1e-10)
    buffer = y.detach().clone()
    got = norm.backward_(y.detach(), grad, step, out=buffer)
    assert got.data_ptr() == buffer.data_ptr()
    for a, b in zip((got, norm.sum_gx, norm.sum_g), expected):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)


def test_halo_pads_the_faces_with_zero_planes(fresh_seed):
    x = torch.randn(1, 2, 4, 3, 3, generator=torch.Generator().manual_seed(fresh_seed))
    padded = F.pad(x, (0, 0, 0, 0, 1, 1))
    for a, b in [(0, 1), (0, 4), (1, 3), (3, 4)]:
        torch.testing.assert_close(halo(x, a, b), padded[:, :, a:b + 2], atol=0, rtol=0)


@pytest.mark.parametrize("shape, dtype, planes, sized_for_onednn", [
    # an eighth (8) would fall under oneDNN's size; 9 and 10 leave a last chunk under it
    ((1, 32, 64, 60, 80), torch.float32, 11, True),
    ((1, 32, 64, 32, 40), torch.bfloat16, 22, True),
    ((1, 32, 64, 60, 80), torch.float64, 8, False),    # no oneDNN kernel for float64: an eighth
    ((2, 32, 64, 60, 80), torch.float32, 8, False),    # batches of two take oneDNN at any size
    ((1, 32, 64, 270, 480), torch.float32, 4, False),  # CHUNK_ELEMENTS caps it
    ((1, 8, 5, 2, 2), torch.float32, 5, False),        # never more than the volume
])
def test_chunk_planes_keeps_cpu_chunks_on_onednn(shape, dtype, planes, sized_for_onednn):
    assert chunk_planes(torch.empty(shape, dtype=dtype)) == planes
    B, C, D, h, _ = shape
    if sized_for_onednn:  # every chunk's halo, the last one's too, over the threshold
        assert B * C * (planes + 2) * h > ONEDNN_MIN_NCDH
        assert D % planes == 0 or B * C * (D % planes + 2) * h > ONEDNN_MIN_NCDH


def test_chunk_planes_under_a_one_element_cap_is_two(monkeypatch):
    monkeypatch.setattr(chunked, "CHUNK_ELEMENTS", 1)
    assert chunk_planes(torch.empty(1, 32, 64, 60, 80)) == 2


@pytest.mark.parametrize("shape, dtype, step, planes", [
    # 12 input planes (6 outputs) pass 32*12*60 > 20480, but 32 = 5*6 + 2 leaves a short last chunk
    ((1, 32, 64, 60, 80), torch.float32, 9, 8),
    ((1, 32, 64, 60, 80), torch.float64, 8, 4),      # half the step, as many input planes
    ((1, 32, 64, 270, 480), torch.bfloat16, 4, 2),   # oneDNN's size reached by 2 planes already
    ((1, 4, 7, 3, 3), torch.float32, 2, 3),          # never more than the output planes
    ((1, 4, 7, 3, 3), torch.float64, 1, 1),          # at least one
])
def test_pool_chunk_planes_reads_enough_input_planes(shape, dtype, step, planes):
    assert pool_chunk_planes(torch.empty(shape, dtype=dtype), step) == planes


def test_pool_chunk_planes_under_a_one_element_cap_is_half_the_step(monkeypatch):
    monkeypatch.setattr(chunked, "CHUNK_ELEMENTS", 1)
    assert pool_chunk_planes(torch.empty(1, 32, 64, 60, 80), 2) == 1

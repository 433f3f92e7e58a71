"""The efficient formulation of MVDNet computes the authors' function.

The split convolutions (nassd.models.lean.split_conv) against ``F.conv3d`` of the concatenated
volume they avoid, and the whole model (``efficient=True``, fused ops, checkpointing) against the
authors' formulation (reference ops, no checkpointing) in float64: outputs, every parameter's
gradient and the BatchNorm running statistics, in train and eval mode, with and without NNet,
for the concat and the correlation volume.
"""
import pytest
import torch
import torch.nn.functional as F

from conftest import TOL, noncontiguous
from model_helpers import random_inputs, single_thread, tiny_mvdnet
from nassd.models import voxel_coordinates
from nassd.models.lean.split_conv import coordinate_conv3d, split_conv3d, sweep_conv3d

_single_thread = pytest.fixture(scope="module", autouse=True)(single_thread)
F64 = TOL[torch.float64]


def _rand(g, *shape, device):
    return torch.randn(*shape, generator=g, dtype=torch.float64).to(device)


@pytest.mark.parametrize("planes", [1, 2, 5])
def test_sweep_conv3d_is_the_conv_of_the_concat_volume(device, fresh_seed, planes):
    g = torch.Generator().manual_seed(fresh_seed)
    B, C, h, w, cout = 2, 3, 5, 7, 4
    ref = noncontiguous(_rand(g, B, C, h, w, device=device))
    warped = noncontiguous(_rand(g, B, C, planes, h, w, device=device))
    weight = _rand(g, cout, 2 * C, 3, 3, 3, device=device)
    volume = torch.cat([ref.unsqueeze(2).expand(-1, -1, planes, -1, -1), warped], 1)
    torch.testing.assert_close(sweep_conv3d(weight, ref, warped),
                               F.conv3d(volume, weight, padding=1), **F64)


def test_coordinate_conv3d_is_the_conv_of_the_voxel_coordinates(device, fresh_seed):
    from nassd.models.cost_volume import voxel_coordinate_factors
    g = torch.Generator().manual_seed(fresh_seed)
    B, D, h, w, cout = 2, 9, 5, 7, 4
    K = torch.tensor([[6.0, 0, 3.1], [0, 5.5, 1.9], [0, 0, 1]], dtype=torch.float64)
    K = K.expand(B, 3, 3).to(device)
    depths = torch.cat([torch.full((B, 1), float("inf")), 1 + 4 * torch.rand(B, D - 1, generator=g,
                        dtype=torch.float64)], 1).to(device)
    weight = _rand(g, cout, 3, 3, 3, 3, device=device)
    rest = _rand(g, B, cout, D, h, w, device=device)
    expected = rest + F.conv3d(voxel_coordinates(depths, K, h, w), weight, padding=1)
    got = coordinate_conv3d(rest.clone(), weight, *voxel_coordinate_factors(depths, K, h, w))
    torch.testing.assert_close(got, expected, **F64)


def test_split_conv3d_is_the_conv_of_the_concatenation(device, fresh_seed):
    g = torch.Generator().manual_seed(fresh_seed)
    parts = [noncontiguous(_rand(g, 1, c, 3, 4, 5, device=device)) for c in (2, 3)]
    weight = _rand(g, 4, 5, 3, 3, 3, device=device)
    torch.testing.assert_close(split_conv3d(weight, parts),
                               F.conv3d(torch.cat(parts, 1), weight, padding=1), **F64)
    with pytest.raises(ValueError, match="5 channels but the weight takes 6"):
        split_conv3d(_rand(g, 4, 6, 3, 3, 3, device=device), parts)


def test_split_convolutions_gradcheck(fresh_seed):
    g = torch.Generator().manual_seed(fresh_seed)
    ref = _rand(g, 1, 2, 3, 4, device="cpu").requires_grad_()
    warped = _rand(g, 1, 2, 3, 3, 4, device="cpu").requires_grad_()
    weight = _rand(g, 2, 4, 3, 3, 3, device="cpu").requires_grad_()
    assert torch.autograd.gradcheck(sweep_conv3d, (weight, ref, warped))
    coord_w = _rand(g, 2, 3, 3, 3, 3, device="cpu").requires_grad_()
    rest = _rand(g, 1, 2, 3, 3, 4, device="cpu").requires_grad_()
    rx, ry = _rand(g, 1, 3, 4, device="cpu"), _rand(g, 1, 3, 4, device="cpu")
    w = _rand(g, 1, 3, device="cpu")
    assert torch.autograd.gradcheck(lambda r, k: coordinate_conv3d(r.clone(), k, rx, ry, w),
                                    (rest, coord_w))


def _random_running_stats(model, seed):
    """Running statistics other than the initial ones, the same for the same seed."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            shape, dtype = m.running_mean.shape, m.running_mean.dtype
            m.running_mean.copy_(torch.rand(shape, generator=g, dtype=dtype) - 0.5)
            m.running_var.copy_(0.5 + 1.5 * torch.rand(shape, generator=g, dtype=dtype))


def _run(model, inputs):
    ref, src, K, T = inputs
    out = model(ref, src, K, T, return_probability=True)
    loss = out.depth.mean() + 0.5 * out.depth_init.mean()
    if out.normal is not None:  # a weighting that reaches every normal component
        loss = loss + (out.normal * torch.linspace(-1, 1, out.normal.numel(), dtype=out.normal.dtype,
                                                   device=out.normal.device).view_as(out.normal)).sum()
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    return out, grads, {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("train", [True, False], ids=["train", "eval"])
@pytest.mark.parametrize("with_nnet", [True, False], ids=["nnet", "no_nnet"])
@pytest.mark.parametrize("cost_mode", ["concat", "correlation"])
def test_efficient_model_is_the_authors_function(device, fresh_seed, train, with_nnet, cost_mode):
    g = torch.Generator().manual_seed(fresh_seed)
    inputs = [t.to(device) for t in random_inputs(2, 2, 32, 28, dtype=torch.float64,
                                                 seed=int(torch.randint(1 << 30, (1,), generator=g)))]
    results = {}
    for efficient in (False, True):
        model = tiny_mvdnet(num_planes=8, seed=fresh_seed, with_nnet=with_nnet, cost_mode=cost_mode,
                            groups=4, ops="fused" if efficient else "reference",
                            checkpoint=efficient, efficient=efficient).double().to(device)
        if not train:
            _random_running_stats(model, fresh_seed)
        results[efficient] = _run(model.train(train), inputs)
    (out0, g0, s0), (out1, g1, s1) = results[False], results[True]
    for name in ("depth_init", "depth", "normal", "probability"):
        a, b = getattr(out0, name), getattr(out1, name)
        assert (a is None) == (b is None) == (name == "normal" and not with_nnet)
        if a is not None:
            torch.testing.assert_close(b, a, atol=1e-9, rtol=1e-8, msg=name)
    assert g0.keys() == g1.keys()
    for name in g0:
        assert g0[name] is not None and g1[name] is not None, name
        torch.testing.assert_close(g1[name], g0[name], atol=1e-8, rtol=1e-7, msg=name)
    # Whole-batch statistics, counted once: the running statistics end equal too.
    for name in s0:
        torch.testing.assert_close(s1[name], s0[name], atol=1e-12, rtol=1e-10, msg=name)


def test_efficient_is_a_switch_of_the_same_parameters():
    model = tiny_mvdnet(num_planes=8, ops="reference")
    state = model.state_dict()
    assert not model.aggregation.efficient and not model.nnet.efficient
    model.configure(efficient=True)
    assert model.aggregation.efficient and model.nnet.efficient
    assert model.state_dict().keys() == state.keys()


@pytest.mark.parametrize("efficient", [False, True], ids=["authors", "efficient"])
def test_channels_last_weights_compute_the_same_function(device, fresh_seed, efficient):
    # TrainConfig.channels_last (on by default on the CPU) only re-lays out the convolution
    # weights: the Conv3d weights NDHWC, the Conv2d and slice-network weights NHWC.
    from nassd.models.backend import SliceNet
    from nassd.models.inference import to_channels_last_2d, to_channels_last_3d
    inputs = [t.to(device) for t in random_inputs(2, 2, 32, 28, dtype=torch.float64,
                                                 seed=fresh_seed % (1 << 30))]
    results = []
    for channels_last in (False, True):
        model = tiny_mvdnet(num_planes=8, seed=fresh_seed, ops="fused", checkpoint=efficient,
                            efficient=efficient).double().to(device).train()
        if channels_last:
            assert to_channels_last_3d(model) > 0
            assert all(m.weight.is_contiguous(memory_format=torch.channels_last_3d)
                       for m in model.modules() if isinstance(m, torch.nn.Conv3d))
            assert to_channels_last_2d(model) > 0
            two_d = [m.weight for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
            two_d += [w for m in model.modules() if isinstance(m, SliceNet) for w in m.weights]
            assert two_d and all(w.is_contiguous(memory_format=torch.channels_last) for w in two_d)
        results.append(_run(model, inputs))
    (out0, g0, s0), (out1, g1, s1) = results
    for name in ("depth_init", "depth", "normal"):
        torch.testing.assert_close(getattr(out1, name), getattr(out0, name), atol=1e-9, rtol=1e-8)
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], atol=1e-8, rtol=1e-7, msg=name)
    for name in s0:
        torch.testing.assert_close(s1[name], s0[name], atol=1e-12, rtol=1e-10, msg=name)

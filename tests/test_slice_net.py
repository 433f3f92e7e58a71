"""nassd::slice_net (chunked, recompute-in-backward) against the slice loop of the reference."""
import pytest
import torch

import nassd_ext
from nassd_ext import reference

from conftest import TOL, noncontiguous

NNET_DILATIONS = (1, 2, 4, 6, 8, 1, 1)


def make_inputs(device, dtype, B=2, C=3, S=5, H=7, W=13, Cs=2, widths=(6, 5, 3),
                dilations=(1, 2, 1), seed=0, with_shared=True):
    g = torch.Generator().manual_seed(seed)
    volume = torch.randn(B, C, S, H, W, generator=g, dtype=torch.float64)
    shared = torch.randn(B, Cs, H, W, generator=g, dtype=torch.float64) if with_shared else None
    cin, weights = C + (Cs if with_shared else 0), []
    for cout in widths:
        weights.append(torch.randn(cout, cin, 3, 3, generator=g, dtype=torch.float64) / (3 * cin ** 0.5))
        cin = cout
    cast = lambda t: None if t is None else t.to(device=device, dtype=dtype)  # noqa: E731
    return cast(volume), [cast(w) for w in weights], list(dilations), cast(shared)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("reduce", ["sum", "normalized_sum", "none"])
@pytest.mark.parametrize("chunk", [1, 2, 5, None])
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_reference(device, dtype, reduce, chunk, seed):
    volume, weights, dilations, shared = make_inputs(device, dtype, seed=seed)
    got = nassd_ext.slice_net(volume, weights, dilations, shared, 0.1, reduce, chunk)
    want = reference.slice_net(volume, weights, dilations, shared, 0.1, reduce, chunk)
    torch.testing.assert_close(got, want, **TOL[dtype])


@pytest.mark.parametrize("reduce", ["sum", "normalized_sum", "none"])
@pytest.mark.parametrize("with_shared", [True, False])
def test_backward_matches_reference(device, reduce, with_shared):
    volume, weights, dilations, shared = make_inputs(device, torch.float64, seed=3,
                                                     with_shared=with_shared)
    volume = noncontiguous(volume)
    inputs = [volume, *weights] + ([shared] if with_shared else [])
    grads = {}
    for name, op in (("kernel", nassd_ext.slice_net), ("reference", reference.slice_net)):
        leaves = [t.detach().requires_grad_() for t in inputs]
        sh = leaves[-1] if with_shared else None
        out = op(leaves[0], leaves[1:1 + len(weights)], dilations, sh, 0.1, reduce, 2)
        upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(7),
                               dtype=out.dtype).to(out.device)
        grads[name] = torch.autograd.grad((out * upstream).sum(), leaves)
    for got, want in zip(grads["kernel"], grads["reference"]):
        torch.testing.assert_close(got, want, **TOL[torch.float64])


@pytest.mark.parametrize("reduce", ["sum", "normalized_sum", "none"])
def test_gradcheck(device, reduce):
    volume, weights, dilations, shared = make_inputs(device, torch.float64, B=1, C=2, S=3, H=5,
                                                     W=6, Cs=1, widths=(3, 3), dilations=(1, 2))
    inputs = [t.requires_grad_() for t in (volume, *weights, shared)]

    def fn(volume, w0, w1, shared):
        return nassd_ext.slice_net(volume, [w0, w1], dilations, shared, 0.1, reduce, 2)

    # cuDNN's float64 weight gradient sums in a varying order: allow that much nondeterminism.
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, nondet_tol=1e-12)


def test_nnet_configuration(device):
    """The paper's NNet: 7 layers, dilations (1,2,4,6,8,1,1), unit normals out."""
    volume, weights, dilations, _ = make_inputs(device, torch.float32, C=4, S=4, H=9, W=11,
                                                widths=(8, 8, 8, 8, 8, 8, 3),
                                                dilations=NNET_DILATIONS, with_shared=False)
    normal = nassd_ext.slice_net(volume, weights, dilations, reduce="normalized_sum")
    assert normal.shape == (2, 3, 9, 11)
    torch.testing.assert_close(normal.norm(dim=1), torch.ones(2, 9, 11, device=device))
    torch.testing.assert_close(normal, reference.slice_net(volume, weights, dilations,
                                                          reduce="normalized_sum"), **TOL[torch.float32])


@pytest.mark.parametrize("reduce", ["sum", "none"])
def test_opcheck(device, reduce):
    volume, weights, dilations, shared = make_inputs(device, torch.float64, B=1, S=3, H=5, W=6)
    args = (volume.requires_grad_(), [w.requires_grad_() for w in weights], dilations,
            shared.requires_grad_(), 0.1, reduce, 2)
    torch.library.opcheck(torch.ops.nassd.slice_net.default, args)


def test_compile_fullgraph(device):
    volume, weights, dilations, shared = make_inputs(device, torch.float32)

    @torch.compile(fullgraph=True, backend="aot_eager")
    def f(v, s):
        return torch.ops.nassd.slice_net(v, weights, dilations, s, 0.1, "sum", 2).sum()

    torch.testing.assert_close(f(volume, shared),
                               reference.slice_net(volume, weights, dilations, shared).sum(),
                               **TOL[torch.float32])


def test_empty_batch(device):
    volume, weights, dilations, shared = make_inputs(device, torch.float32, B=0)
    out = nassd_ext.slice_net(volume.requires_grad_(), weights, dilations, shared)
    assert out.shape == (0, 3, 7, 13)
    out.sum().backward()
    assert volume.grad.shape == volume.shape


@pytest.mark.parametrize("bad, match", [
    (dict(reduce="mean"), "reduce"),
    (dict(dilations=[1, 2]), "dilations"),
    (dict(shared=torch.zeros(2, 2, 6, 13)), "shared"),
    (dict(weights_cin=4), r"weights\[0\]"),
    (dict(volume_rank=4), "volume"),
])
def test_bad_input(bad, match):
    volume, weights, dilations, shared = make_inputs("cpu", torch.float32)
    if "weights_cin" in bad:
        weights[0] = torch.zeros(6, bad["weights_cin"], 3, 3)
    if "volume_rank" in bad:
        volume = volume[:, :, 0]
    kwargs = dict(shared=bad.get("shared", shared), reduce=bad.get("reduce", "sum"))
    with pytest.raises((ValueError, TypeError), match=match):
        nassd_ext.slice_net(volume, weights, bad.get("dilations", dilations), **kwargs)


def test_autocast_bf16():
    """Under autocast the wrapper runs the slices in bfloat16, as autocast runs conv2d."""
    volume, weights, dilations, shared = make_inputs("cpu", torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = nassd_ext.slice_net(volume, weights, dilations, shared)
        want = reference.slice_net(volume, weights, dilations, shared)
    assert got.dtype == want.dtype == torch.bfloat16
    torch.testing.assert_close(got, want, **TOL[torch.bfloat16])


@pytest.mark.parametrize("reduce", ["sum", "normalized_sum", "none"])
def test_fresh_seed(device, reduce, fresh_seed):
    volume, weights, dilations, shared = make_inputs(device, torch.float64, seed=fresh_seed)
    torch.testing.assert_close(
        nassd_ext.slice_net(volume, weights, dilations, shared, 0.1, reduce, 2),
        reference.slice_net(volume, weights, dilations, shared, 0.1, reduce), **TOL[torch.float64])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("reduce", ["sum", "normalized_sum", "none"])
@pytest.mark.parametrize("with_shared", [True, False])
def test_channels_last_weights(device, dtype, reduce, with_shared, fresh_seed, monkeypatch):
    """NHWC weights fold the slices into an NHWC batch: the same outputs and gradients, and each
    weight's gradient comes back in that weight's layout (no copy at accumulation)."""
    # cuDNN picks other algorithms for NHWC; with TF32 (torch's default for cuDNN convolutions)
    # the two layouts then round float32 products to 10 bits differently (1e-3 apart).
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    if torch.device(device).type == "cpu" and dtype == torch.float32:
        pytest.skip("oneDNN's channels-last weight gradients: no default CPU path takes them "
                    "(TrainConfig.channels_last keeps the 2D weights contiguous)")
    volume, weights, dilations, shared = make_inputs(device, dtype, seed=fresh_seed, S=6, H=9,
                                                     W=11, with_shared=with_shared)
    volume = noncontiguous(volume)
    results = {}
    for layout in (torch.contiguous_format, torch.channels_last):
        ws = [w.detach().contiguous(memory_format=layout).requires_grad_() for w in weights]
        leaves = [volume.detach().requires_grad_()] + ws
        sh = None
        if with_shared:
            sh = shared.detach().requires_grad_()
            leaves.append(sh)
        out = nassd_ext.slice_net(leaves[0], ws, dilations, sh, 0.1, reduce, 4)
        upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(fresh_seed),
                               dtype=out.dtype).to(out.device)
        grads = torch.autograd.grad((out * upstream).sum(), leaves)
        for w, g in zip(ws, grads[1:1 + len(ws)]):
            assert g.is_contiguous(memory_format=layout), (g.shape, g.stride())
        results[layout] = (out, grads)
    (out_a, grads_a), (out_b, grads_b) = results.values()
    torch.testing.assert_close(out_b, out_a, **TOL[dtype])
    for got, want in zip(grads_b, grads_a):
        torch.testing.assert_close(got, want, **TOL[dtype])

"""nassd::normalized_slice_sum and its backward against nassd_ext.reference.normalized_slice_sum."""
import pytest
import torch

import nassd_ext
from nassd_ext import reference
from conftest import TOL, noncontiguous

LOW = (torch.float16, torch.bfloat16)


def make_x(shape, dtype, device, seed, zero_pixels=False):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=gen, dtype=torch.float64)
    if zero_pixels:
        # Pixels whose slice sum is exactly 0: the norm is below eps there.
        x[:, :, :, 0, :2] = 0
    return x.to(dtype=dtype, device=device)


def reference_dtype(dtype):
    return torch.float32 if dtype in LOW else dtype


class TestNormalizedSliceSum:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
    @pytest.mark.parametrize("contiguous", [True, False])
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_forward(self, device, dtype, contiguous, seed):
        x = make_x((2, 5, 3, 7, 13), dtype, device, seed, zero_pixels=True)
        if not contiguous:
            x = noncontiguous(x)
        y = nassd_ext.normalized_slice_sum(x)
        expected = reference.normalized_slice_sum(x.to(reference_dtype(dtype)))
        assert y.dtype == dtype and y.shape == (2, 3, 7, 13)
        torch.testing.assert_close(y.to(expected.dtype), expected, **TOL[dtype])
        assert (y[:, :, 0, :2] == 0).all()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
    @pytest.mark.parametrize("contiguous", [True, False])
    @pytest.mark.parametrize("shape", [(2, 5, 3, 7, 13), (1, 1, 4, 3, 300), (3, 8, 1, 5, 5)])
    def test_backward(self, device, dtype, contiguous, shape):
        x = make_x(shape, dtype, device, seed=3)
        grad = make_x(shape[:1] + shape[2:], dtype, device, seed=4)
        if not contiguous:
            x, grad = noncontiguous(x), noncontiguous(grad)
        x.requires_grad_(True)
        (got,) = torch.autograd.grad(nassd_ext.normalized_slice_sum(x), x, grad)
        xr = x.detach().to(reference_dtype(dtype)).requires_grad_(True)
        (expected,) = torch.autograd.grad(reference.normalized_slice_sum(xr), xr,
                                          grad.to(xr.dtype))
        assert got.dtype == dtype and got.shape == x.shape
        torch.testing.assert_close(got.to(expected.dtype), expected, **TOL[dtype])

    def test_backward_below_eps(self, device):
        # Where |s| < eps the denominator is the constant eps: grad_x = g / eps on every slice.
        x = make_x((1, 4, 3, 2, 3), torch.float64, device, seed=5) * 1e-4
        x.requires_grad_(True)
        grad = make_x((1, 3, 2, 3), torch.float64, device, seed=6)
        (got,) = torch.autograd.grad(nassd_ext.normalized_slice_sum(x, eps=1.0), x, grad)
        (expected,) = torch.autograd.grad(reference.normalized_slice_sum(x, eps=1.0), x, grad)
        torch.testing.assert_close(got, expected, **TOL[torch.float64])
        torch.testing.assert_close(got, grad.unsqueeze(1).expand_as(x), **TOL[torch.float64])

    def test_zero_sum_is_finite(self, device):
        x = torch.zeros(2, 3, 3, 4, 5, dtype=torch.float64, device=device, requires_grad=True)
        y = nassd_ext.normalized_slice_sum(x)
        assert (y == 0).all()
        (g,) = torch.autograd.grad(y, x, torch.ones_like(y))
        assert torch.isfinite(g).all()
        torch.testing.assert_close(g, torch.full_like(x, 1e12))

    def test_gradcheck(self, device):
        x = make_x((2, 3, 3, 4, 5), torch.float64, device, seed=7).requires_grad_(True)
        assert torch.autograd.gradcheck(nassd_ext.normalized_slice_sum, (x,))

    @pytest.mark.parametrize("requires_grad", [False, True])
    def test_opcheck(self, device, requires_grad):
        x = make_x((2, 3, 3, 4, 5), torch.float32, device, seed=8).requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.nassd.normalized_slice_sum.default, (x, 1e-12))
        grad = make_x((2, 3, 4, 5), torch.float32, device, seed=9)
        torch.library.opcheck(torch.ops.nassd._normalized_slice_sum_backward.default,
                              (grad, x.detach(), 1e-12))

    def test_backward_writes_one_slice(self, device, fresh_seed):
        # Every slice has the same gradient: the backward op writes (B,1,C,H,W) once and returns
        # it expanded over S, equal to the reference's gradient.
        x = make_x((2, 6, 3, 5, 7), torch.float64, device, seed=fresh_seed)
        grad = make_x((2, 3, 5, 7), torch.float64, device, seed=fresh_seed + 1)
        got = torch.ops.nassd._normalized_slice_sum_backward(grad, x, 1e-12)
        assert got.shape == x.shape and got.stride(1) == 0
        xr = x.clone().requires_grad_(True)
        (expected,) = torch.autograd.grad(reference.normalized_slice_sum(xr), xr, grad)
        torch.testing.assert_close(got, expected, **TOL[torch.float64])

    def test_autograd_is_registered_in_cpp(self):
        # A C++ kernel for the Autograd key: the backward runs no Python.
        assert torch._C._dispatch_has_kernel_for_dispatch_key("nassd::normalized_slice_sum",
                                                              "Autograd")

    def test_compile(self, device):
        x = make_x((2, 3, 3, 4, 5), torch.float32, device, seed=10).requires_grad_(True)
        compiled = torch.compile(nassd_ext.normalized_slice_sum, fullgraph=True, backend="aot_eager")
        y = compiled(x)
        y.square().sum().backward()
        expected = x.detach().requires_grad_(True)
        yr = reference.normalized_slice_sum(expected)
        yr.square().sum().backward()
        torch.testing.assert_close(y, yr, **TOL[torch.float32])
        torch.testing.assert_close(x.grad, expected.grad, **TOL[torch.float32])

    @pytest.mark.parametrize("shape", [(0, 3, 3, 4, 5), (2, 0, 3, 4, 5), (2, 3, 3, 0, 5)])
    def test_empty(self, device, shape):
        x = torch.zeros(shape, device=device, requires_grad=True)
        y = nassd_ext.normalized_slice_sum(x)
        torch.testing.assert_close(y, reference.normalized_slice_sum(x))
        (g,) = torch.autograd.grad(y.sum(), x)
        assert g.shape == x.shape

    def test_bad_input(self, device):
        with pytest.raises(ValueError, match="x must be"):
            nassd_ext.normalized_slice_sum(torch.zeros(2, 3, 4, 5, device=device))
        with pytest.raises(TypeError, match="x must be"):
            nassd_ext.normalized_slice_sum(torch.zeros(1, 2, 3, 4, 5, dtype=torch.int64,
                                                       device=device))
        x = torch.zeros(1, 2, 3, 4, 5, device=device)
        with pytest.raises(ValueError, match="eps"):
            nassd_ext.normalized_slice_sum(x, eps=-1.0)
        with pytest.raises(RuntimeError, match="grad must be"):
            torch.ops.nassd._normalized_slice_sum_backward(torch.zeros(1, 3, 4, 4, device=device),
                                                           x, 1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_below_eps_divides_by_eps(device, dtype, fresh_seed):
    # 0 < |s| < eps: the result is s / eps, a short vector, not s itself nor a unit vector.
    eps = 1e-3
    x = make_x((2, 4, 3, 5, 7), torch.float64, "cpu", fresh_seed)
    s = x.sum(1, keepdim=True)
    scale = torch.ones(2, 1, 1, 5, 7, dtype=torch.float64)
    lengths = s.norm(dim=2, keepdim=True)[..., ::2, :]
    scale[..., ::2, :] = eps * torch.linspace(0.05, 0.8, 7, dtype=torch.float64) / lengths
    x = (x * scale).to(dtype=dtype, device=device)
    expected_sum = x.double().sum(1)
    expected = expected_sum / expected_sum.norm(dim=1, keepdim=True).clamp(min=eps)
    below = expected_sum.norm(dim=1) < eps
    assert below[:, ::2].all() and not below[:, 1::2].any()
    for op in (nassd_ext.normalized_slice_sum, reference.normalized_slice_sum):
        y = op(x, eps=eps)
        torch.testing.assert_close(y.double(), expected.to(y.device), **TOL[dtype])
        lengths = y.double().norm(dim=1)
        torch.testing.assert_close(lengths[below], (expected_sum.norm(dim=1) / eps)[below].to(y.device),
                                   **TOL[dtype])

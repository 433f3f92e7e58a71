"""nassd::soft_argmin_depth and its backward against nassd_ext.reference.soft_argmin_depth."""
import pytest
import torch

import nassd_ext
from nassd_ext import reference
from nassd.models import soft_argmin_depth as model_soft_argmin
from conftest import TOL, noncontiguous

DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]


def plane_depths(B, D, mindepth=0.5):
    """DPSNet's planes (DESIGN §2): plane k at mindepth * D / k, plane 0 at infinity."""
    k = torch.arange(D, dtype=torch.float64)
    return (mindepth * D / k).expand(B, D).contiguous()


def make_inputs(B, D, h, w, dtype, device, seed, spread=3.0):
    gen = torch.Generator().manual_seed(seed)
    cost = spread * torch.randn(B, 1, D, h, w, generator=gen, dtype=torch.float64)
    return cost.to(dtype=dtype, device=device), plane_depths(B, D).to(device)


def opmath(dtype):
    return torch.float64 if dtype == torch.float64 else torch.float32


class TestSoftArgminDepth:
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("contiguous", [True, False])
    @pytest.mark.parametrize("factor", [1, 3, 4])
    def test_forward(self, device, dtype, contiguous, factor, fresh_seed):
        cost, depths = make_inputs(2, 7, 5, 9, dtype, device, fresh_seed)
        if not contiguous:
            cost, depths = noncontiguous(cost), noncontiguous(depths)
        got = nassd_ext.soft_argmin_depth(cost, depths, factor)
        expected = reference.soft_argmin_depth(cost, depths, factor)
        assert got.dtype == opmath(dtype) and got.shape == (2, 1, 5 * factor, 9 * factor)
        # Both read the same (low-precision) cost and compute in float32/float64.
        torch.testing.assert_close(got, expected, **TOL[opmath(dtype)])

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("contiguous", [True, False])
    @pytest.mark.parametrize("shape", [(2, 7, 5, 9), (1, 3, 1, 1), (3, 2, 4, 3)])
    def test_backward(self, device, dtype, contiguous, shape, fresh_seed):
        cost, depths = make_inputs(*shape, dtype, device, fresh_seed)
        B, _, h, w = shape
        grad = torch.randn(B, 1, 4 * h, 4 * w, generator=torch.Generator().manual_seed(fresh_seed),
                           dtype=torch.float64).to(device, opmath(dtype))
        if not contiguous:
            cost, grad = noncontiguous(cost), noncontiguous(grad)
        cost.requires_grad_(True)
        (got,) = torch.autograd.grad(nassd_ext.soft_argmin_depth(cost, depths, 4), cost, grad)
        (expected,) = torch.autograd.grad(reference.soft_argmin_depth(cost, depths, 4), cost, grad)
        assert got.dtype == dtype and got.shape == cost.shape
        # Gradients scale with depth^2: compare relative. When the mass sits on the plane at
        # infinity the clamp passes no gradient and both must be zero (scale 1).
        scale = expected.abs().max().item() or 1.0
        if dtype == torch.float64:
            torch.testing.assert_close(got / scale, expected / scale, **TOL[dtype])
            return
        # dL/dl_k = a p_k (w_k - E) cancels where E is near a plane's w_k, so in float32 both
        # the kernel and the reference can be off by far more than their inputs' rounding
        # there. Both are held to the float64 truth on the same (rounded) inputs: the kernel
        # no further from it than a few times the reference, or within the dtype's tolerance.
        cost64 = cost.detach().double().requires_grad_(True)
        (truth,) = torch.autograd.grad(reference.soft_argmin_depth(cost64, depths.double(), 4),
                                       cost64, grad.double())
        kernel_error = (got.double() - truth).abs().max().item() / scale
        reference_error = (expected.double() - truth).abs().max().item() / scale
        assert kernel_error <= max(4 * reference_error, TOL[dtype]["atol"]), \
            (kernel_error, reference_error)

    def test_two_plane_mixture_is_harmonic(self, device):
        # Half the mass on z1 = 1 and half on z2 = 4: 1 / E[1/z] = 1.6, where E[z] would be 2.5.
        depths = torch.tensor([[float("inf"), 4.0, 2.0, 1.0]], dtype=torch.float64, device=device)
        cost = torch.full((1, 1, 4, 3, 5), -60.0, dtype=torch.float64, device=device)
        cost[:, :, 1] = cost[:, :, 3] = 0.0
        for ops in ("fused", "reference"):
            depth, _ = model_soft_argmin(cost, depths, 4, ops)
            torch.testing.assert_close(depth, torch.full_like(depth, 1.6))

    def test_plane_at_infinity_is_finite(self, device):
        # All the mass on the plane at infinity: E = 0 is clamped at 1% of the smallest finite
        # plane's inverse depth (1/4), so the depth is 400; the clamp passes no gradient.
        depths = torch.tensor([[float("inf"), 4.0, 2.0]], dtype=torch.float64, device=device)
        cost = torch.full((1, 1, 3, 2, 3), -800.0, dtype=torch.float64, device=device)
        cost[:, :, 0] = 0.0
        cost.requires_grad_(True)
        depth = nassd_ext.soft_argmin_depth(cost, depths, 2)
        torch.testing.assert_close(depth, torch.full_like(depth, 400.0))
        (g,) = torch.autograd.grad(depth.sum(), cost)
        assert (g == 0).all()

    def test_peaked_cost_reads_the_feature_grid(self, device):
        # Image pixel factor*i reads feature pixel i exactly: a cost peaked on plane k there
        # gives plane k's depth at those pixels (DESIGN §2, align_corners=True).
        D, h, w, factor = 5, 3, 4, 4
        depths = plane_depths(1, D).to(device)
        k = torch.randint(1, D, (h, w), generator=torch.Generator().manual_seed(3)).to(device)
        cost = torch.nn.functional.one_hot(k, D).permute(2, 0, 1)[None, None].double() * 80.0
        depth = nassd_ext.soft_argmin_depth(cost, depths, factor)
        torch.testing.assert_close(depth[0, 0, ::factor, ::factor], depths[0][k])

    @pytest.mark.parametrize("factor", [1, 3])
    def test_gradcheck(self, device, factor, fresh_seed):
        cost, depths = make_inputs(1, 3, 2, 3, torch.float64, device, fresh_seed, spread=1.0)
        cost.requires_grad_(True)
        assert torch.autograd.gradcheck(
            lambda c: nassd_ext.soft_argmin_depth(c, depths, factor), (cost,))

    @pytest.mark.parametrize("requires_grad", [False, True])
    def test_opcheck(self, device, requires_grad):
        cost, depths = make_inputs(2, 5, 3, 4, torch.float32, device, seed=8)
        cost.requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.nassd.soft_argmin_depth.default, (cost, depths, 4))
        grad = torch.randn(2, 1, 12, 16, device=device)
        torch.library.opcheck(torch.ops.nassd._soft_argmin_depth_backward.default,
                              (grad, cost.detach(), depths, 4))

    def test_compile(self, device):
        cost, depths = make_inputs(2, 5, 3, 4, torch.float32, device, seed=10)
        cost.requires_grad_(True)
        compiled = torch.compile(nassd_ext.soft_argmin_depth, fullgraph=True, backend="aot_eager")
        compiled(cost, depths, 4).square().sum().backward()
        expected = cost.detach().requires_grad_(True)
        depth = reference.soft_argmin_depth(expected, depths, 4)
        depth.square().sum().backward()
        torch.testing.assert_close(compiled(cost, depths, 4), depth, **TOL[torch.float32])
        torch.testing.assert_close(cost.grad, expected.grad, **TOL[torch.float32])

    def test_keeps_no_image_resolution_volume(self, device):
        # What autograd saves for backward: the low-resolution cost and the depths only.
        cost, depths = make_inputs(1, 6, 5, 7, torch.float32, device, seed=11)
        cost.requires_grad_(True)
        saved = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.numel()) or t,
                                                      lambda t: t):
            nassd_ext.soft_argmin_depth(cost, depths, 4)
        assert sorted(saved) == sorted([cost.numel(), depths.numel()])

    def test_autocast_bf16(self, device):
        cost, depths = make_inputs(1, 6, 3, 5, torch.float32, device, seed=12)
        with torch.autocast(device.type, dtype=torch.bfloat16):
            got = nassd_ext.soft_argmin_depth(cost, depths, 4)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, reference.soft_argmin_depth(cost, depths, 4),
                                   **TOL[torch.float32])

    def test_probability_on_request(self, device):
        cost, depths = make_inputs(2, 6, 3, 5, torch.float32, device, seed=13)
        depth, none = model_soft_argmin(cost, depths, 4, "fused")
        assert none is None
        _, probability = model_soft_argmin(cost, depths, 4, "fused", return_probability=True)
        assert probability.shape == (2, 6, 12, 20)
        expected = (probability * (1 / depths.float()).view(2, 6, 1, 1)).sum(1, keepdim=True)
        torch.testing.assert_close(depth, 1 / expected, **TOL[torch.float32])

    @pytest.mark.parametrize("shape", [(0, 1, 4, 3, 5), (2, 1, 4, 0, 5)])
    def test_empty(self, device, shape):
        cost = torch.zeros(shape, device=device, requires_grad=True)
        depths = plane_depths(shape[0], shape[2]).to(device)
        depth = nassd_ext.soft_argmin_depth(cost, depths, 4)
        assert depth.shape == (shape[0], 1, 4 * shape[3], 4 * shape[4])
        (g,) = torch.autograd.grad(depth.sum(), cost)
        assert g.shape == cost.shape and (g == 0).all()

    def test_bad_input(self, device):
        cost, depths = make_inputs(2, 4, 3, 5, torch.float32, device, seed=14)
        with pytest.raises(ValueError, match="cost must be"):
            nassd_ext.soft_argmin_depth(cost[:, 0], depths, 4)
        with pytest.raises(ValueError, match="cost must be"):
            nassd_ext.soft_argmin_depth(cost.expand(2, 2, 4, 3, 5), depths, 4)
        with pytest.raises(TypeError, match="cost must be"):
            nassd_ext.soft_argmin_depth(cost.long(), depths, 4)
        with pytest.raises(ValueError, match="depths must be"):
            nassd_ext.soft_argmin_depth(cost, depths[:, :3], 4)
        with pytest.raises(ValueError, match="factor"):
            nassd_ext.soft_argmin_depth(cost, depths, 0)
        # Value checks read the tensor, so they run on CPU tensors only (a GPU read would stall
        # the stream on every call: nassd_ext/_checks._reads_values).
        for bad in ((0.0, -1.0, float("nan")) if cost.device.type == "cpu" else ()):
            planes = depths.clone()
            planes[1, 2] = bad
            for impl in (nassd_ext, reference):
                with pytest.raises(ValueError, match="depths must be positive plane depths"):
                    impl.soft_argmin_depth(cost, planes, 4)
        with pytest.raises(RuntimeError, match="grad must be"):
            torch.ops.nassd._soft_argmin_depth_backward(torch.zeros(2, 1, 3, 5, device=device),
                                                        cost, depths, 4)
        with pytest.raises(RuntimeError, match="depths must be"):
            torch.ops.nassd.soft_argmin_depth(cost, depths[:1], 4)

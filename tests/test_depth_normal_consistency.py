"""nassd::depth_normal_consistency (the paper's L_c) and its backward against the reference."""
import pytest
import torch

import nassd_ext
from nassd_ext import reference
from conftest import TOL, noncontiguous

LOW = (torch.float16, torch.bfloat16)
REDUCTIONS = ["mean", "sum", "none"]


def intrinsics(B, H, W, gen):
    K = torch.zeros(B, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = W * (0.8 + 0.4 * torch.rand(B, generator=gen, dtype=torch.float64))
    K[:, 1, 1] = W * (0.8 + 0.4 * torch.rand(B, generator=gen, dtype=torch.float64))
    K[:, 0, 2] = (W - 1) / 2 + torch.randn(B, generator=gen, dtype=torch.float64)
    K[:, 1, 2] = (H - 1) / 2 + torch.randn(B, generator=gen, dtype=torch.float64)
    K[:, 2, 2] = 1
    return K


def rays(K, H, W):
    """r = ((u-cx)/fx, (v-cy)/fy, 1) as (B,3,H,W), float64."""
    u = torch.arange(W, dtype=torch.float64).view(1, 1, W)
    v = torch.arange(H, dtype=torch.float64).view(1, H, 1)
    rx = (u - K[:, 0, 2].view(-1, 1, 1)) / K[:, 0, 0].view(-1, 1, 1)
    ry = (v - K[:, 1, 2].view(-1, 1, 1)) / K[:, 1, 1].view(-1, 1, 1)
    rx, ry = torch.broadcast_tensors(rx, ry)
    return torch.stack([rx, ry, torch.ones_like(rx)], 1)


def make_inputs(B, H, W, dtype, device, seed, special=True, min_facing=0.0, mask="none"):
    """Random depth, normals facing the camera (|n.r^| / |n| >= min_facing), K and mask.

    ``special`` puts in edge-on normals (n.r = 0 up to rounding), n = 0 and n_z = 0 pixels.
    ``mask``: "none", "bool" or "float" (random, mostly nonzero).
    """
    gen = torch.Generator().manual_seed(seed)
    K = intrinsics(B, H, W, gen)
    r = rays(K, H, W)
    depth = 1 + 4 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    n = torch.randn(B, 3, H, W, generator=gen, dtype=torch.float64)
    n = n / n.norm(dim=1, keepdim=True)
    rhat = r / r.norm(dim=1, keepdim=True)
    cos = (n * rhat).sum(1, keepdim=True)
    n = torch.where(cos > 0, -n, n)  # towards the camera
    cos = -cos.abs()
    if min_facing > 0:
        # Push normals away from edge-on: n = rotate towards -r^ until |n.r^| >= min_facing.
        weak = cos > -min_facing
        n = torch.where(weak, n - 2 * min_facing * rhat, n)
        n = n / n.norm(dim=1, keepdim=True)
    # Normals are not required to be unit: random lengths.
    n = n * (0.5 + torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64))
    if special:
        t = torch.randn(B, 3, H, W, generator=gen, dtype=torch.float64)
        edge_on = torch.cross(r, t, dim=1)  # n.r = 0
        pick = torch.rand(B, 1, H, W, generator=gen) < 0.05
        n = torch.where(pick, edge_on, n)
        n[:, :, 1::7, 2::5] = 0  # n = 0
        n[:, 2, 3::6, 1::4] = 0  # n_z = 0
    if mask == "none":
        m = None
    else:
        keep = torch.rand(B, 1, H, W, generator=gen) > 0.05
        m = keep if mask == "bool" else keep.to(torch.float64) * torch.rand(B, 1, H, W, generator=gen)
        m = m.to(device)
    return (depth.to(dtype=dtype, device=device), n.to(dtype=dtype, device=device),
            K.to(dtype=torch.float32, device=device), m)


def reference_dtype(dtype):
    return torch.float32 if dtype in LOW else dtype


def assert_close_scaled(actual, expected, dtype):
    """Elementwise closeness with the absolute tolerance scaled to the largest expected value.

    Gradients span many orders of magnitude (1/(n.r)^2 near edge-on), and sums of terms that
    cancel carry rounding of the largest term.
    """
    tol = TOL[dtype]
    top = max(1.0, float(expected.abs().max())) if expected.numel() else 1.0
    torch.testing.assert_close(actual.to(expected.dtype), expected, rtol=tol["rtol"],
                               atol=tol["atol"] * top)


def both(depth, normal, K, mask, **kwargs):
    """(kernel, reference) of the loss; the reference in float32 for half inputs."""
    rt = reference_dtype(depth.dtype)
    got = nassd_ext.depth_normal_consistency(depth, normal, K, mask, **kwargs)
    expected = reference.depth_normal_consistency(depth.to(rt), normal.to(rt), K, mask, **kwargs)
    return got, expected


class TestDepthNormalConsistency:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
    @pytest.mark.parametrize("reduction", REDUCTIONS)
    @pytest.mark.parametrize("mask", ["none", "bool", "float"])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_forward(self, device, dtype, reduction, mask, seed):
        depth, normal, K, m = make_inputs(2, 7, 13, dtype, device, seed, mask=mask)
        got, expected = both(depth, normal, K, m, reduction=reduction)
        assert got.dtype == dtype and got.shape == expected.shape
        torch.testing.assert_close(got.to(expected.dtype), expected, **TOL[dtype])

    @pytest.mark.parametrize("reduction", REDUCTIONS)
    def test_fresh_seed(self, device, reduction, fresh_seed):
        """Forward and backward against the reference on inputs from a new seed each run."""
        depth, normal, K, m = make_inputs(2, 9, 14, torch.float64, device, fresh_seed, mask="float")
        results = []
        for op in (nassd_ext.depth_normal_consistency, reference.depth_normal_consistency):
            d, n = depth.detach().requires_grad_(), normal.detach().requires_grad_()
            loss = op(d, n, K, m, reduction=reduction)
            results.append((loss, *torch.autograd.grad(loss.sum(), (d, n))))
        for got, want in zip(*results):
            torch.testing.assert_close(got, want, **TOL[torch.float64])

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("beta,scale", [(0.0, 100.0), (1.0, 100.0), (0.5, 1.0), (1e3, 10.0)])
    def test_forward_parameters(self, device, dtype, beta, scale):
        depth, normal, K, m = make_inputs(3, 11, 9, dtype, device, seed=2, mask="bool")
        for reduction in REDUCTIONS:
            got, expected = both(depth, normal, K, m, beta=beta, scale=scale, eps=0.05,
                                 reduction=reduction)
            torch.testing.assert_close(got, expected, **TOL[dtype])

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_noncontiguous(self, device, dtype):
        depth, normal, K, m = make_inputs(2, 7, 13, dtype, device, seed=3, mask="float")
        for reduction in REDUCTIONS:
            got = nassd_ext.depth_normal_consistency(noncontiguous(depth), noncontiguous(normal),
                                                     noncontiguous(K), noncontiguous(m),
                                                     reduction=reduction)
            expected = reference.depth_normal_consistency(depth, normal, K, m, reduction=reduction)
            torch.testing.assert_close(got, expected, **TOL[dtype])

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
    @pytest.mark.parametrize("reduction", REDUCTIONS)
    @pytest.mark.parametrize("mask", ["none", "bool"])
    @pytest.mark.parametrize("beta", [0.0, 1.0, 1e3])
    def test_backward(self, device, dtype, reduction, mask, beta):
        # Near edge-on, gradients grow as 1/(n.r)^2, past the range of float16.
        depth, normal, K, m = make_inputs(2, 7, 13, dtype, device, seed=4, mask=mask,
                                          min_facing=0.1 if dtype in LOW else 0.0)
        contiguous = beta != 1.0  # one of the three runs on non-contiguous views
        if not contiguous:
            depth, normal = noncontiguous(depth), noncontiguous(normal)
        depth.requires_grad_(True)
        normal.requires_grad_(True)
        out = nassd_ext.depth_normal_consistency(depth, normal, K, m, beta=beta,
                                                 reduction=reduction)
        gen = torch.Generator().manual_seed(5)
        grad = torch.randn(out.shape, generator=gen, dtype=torch.float64)
        got = torch.autograd.grad(out, (depth, normal), grad.to(dtype=dtype, device=device))
        rt = reference_dtype(dtype)
        dr = depth.detach().to(rt).requires_grad_(True)
        nr = normal.detach().to(rt).requires_grad_(True)
        ref = reference.depth_normal_consistency(dr, nr, K, m, beta=beta, reduction=reduction)
        expected = torch.autograd.grad(ref, (dr, nr), grad.to(dtype=rt, device=device))
        for g, e in zip(got, expected):
            assert g.dtype == dtype and torch.isfinite(g).all()
            assert_close_scaled(g, e, dtype)

    @pytest.mark.parametrize("reduction", REDUCTIONS)
    def test_gradcheck(self, device, reduction):
        # Away from the Huber kink (quadratic regime) and from edge-on normals.
        depth, normal, K, m = make_inputs(2, 5, 6, torch.float64, device, seed=6, special=False,
                                          min_facing=0.3, mask="bool")
        depth.requires_grad_(True)
        normal.requires_grad_(True)

        def loss(d, n):
            return nassd_ext.depth_normal_consistency(d, n, K, m, beta=50.0, scale=10.0,
                                                      reduction=reduction)

        assert torch.autograd.gradcheck(loss, (depth, normal))

    @pytest.mark.parametrize("requires_grad", [False, True])
    @pytest.mark.parametrize("reduction", REDUCTIONS)
    def test_opcheck(self, device, requires_grad, reduction):
        depth, normal, K, m = make_inputs(2, 5, 6, torch.float32, device, seed=7, mask="bool")
        depth.requires_grad_(requires_grad)
        normal.requires_grad_(requires_grad)
        args = (depth, normal, K, m, 1.0, 100.0, 1e-3, reduction)
        torch.library.opcheck(torch.ops.nassd.depth_normal_consistency.default, args)
        if not requires_grad:
            torch.library.opcheck(torch.ops.nassd._depth_normal_consistency_forward.default, args)
        grad = torch.ones(2, 2, 5, 6, device=device) if reduction == "none" else \
            torch.tensor(0.5, device=device)
        count = torch.tensor(8, device=device)
        torch.library.opcheck(torch.ops.nassd._depth_normal_consistency_backward.default,
                              (grad, depth.detach(), normal.detach(), K, m, count, 1.0, 100.0,
                               1e-3, reduction))

    @pytest.mark.parametrize("reduction", REDUCTIONS)
    def test_forward_counts_valid_pairs(self, device, reduction, fresh_seed):
        """The forward's count (saved for the backward of "mean") is the number of valid
        (pixel, component) pairs: the reference's mean = sum / count."""
        depth, normal, K, m = make_inputs(2, 9, 14, torch.float64, device, seed=fresh_seed,
                                          mask="bool")
        loss, count = torch.ops.nassd._depth_normal_consistency_forward(
            depth, normal, K, m, 1.0, 100.0, 1e-3, reduction)
        torch.testing.assert_close(
            loss, nassd_ext.depth_normal_consistency(depth, normal, K, m, reduction=reduction))
        assert count.dtype == torch.int64 and count.shape == () and count.device == depth.device
        if reduction == "none":
            assert count.item() == 0
            return
        total = reference.depth_normal_consistency(depth, normal, K, m, reduction="sum")
        mean = reference.depth_normal_consistency(depth, normal, K, m, reduction="mean")
        assert count.item() > 0
        torch.testing.assert_close(total / count.item(), mean, **TOL[torch.float64])

    def test_autograd_is_registered_in_cpp(self):
        # A C++ kernel for the Autograd key: the backward runs no Python.
        assert torch._C._dispatch_has_kernel_for_dispatch_key("nassd::depth_normal_consistency",
                                                              "Autograd")

    def test_compile(self, device):
        depth, normal, K, m = make_inputs(2, 7, 13, torch.float32, device, seed=8, mask="bool")
        depth.requires_grad_(True)
        normal.requires_grad_(True)

        @torch.compile(fullgraph=True, backend="aot_eager")
        def loss(d, n):
            return nassd_ext.depth_normal_consistency(d, n, K, m) * 2

        out = loss(depth, normal)
        got = torch.autograd.grad(out, (depth, normal))
        ref = reference.depth_normal_consistency(depth, normal, K, m) * 2
        expected = torch.autograd.grad(ref, (depth, normal))
        torch.testing.assert_close(out, ref, **TOL[torch.float32])
        for g, e in zip(got, expected):
            assert_close_scaled(g, e, torch.float32)

    def test_deterministic(self, device):
        depth, normal, K, m = make_inputs(4, 60, 70, torch.float32, device, seed=9, mask="bool")
        threads = torch.get_num_threads()
        results = []
        try:
            for n_threads in (1, max(2, threads)):
                torch.set_num_threads(n_threads)
                d = depth.clone().requires_grad_(True)
                out = nassd_ext.depth_normal_consistency(d, normal, K, m, reduction="sum")
                results.append((out, torch.autograd.grad(out, d)[0]))
        finally:
            torch.set_num_threads(threads)
        assert torch.equal(results[0][0], results[1][0])
        assert torch.equal(results[0][1], results[1][1])

    def test_tilted_plane(self, device):
        # Depth of the plane n.X = c seen through K: X = Z r, so Z = c / (n.r), and the normal
        # estimate dZ/du = -n_x Z / (f_x n.r) is exact; Sobel differs from it by O(1/f^2) only.
        H, W = 24, 32
        K = torch.tensor([[[100.0, 0, 15.2], [0, 90.0, 11.7], [0, 0, 1]]], dtype=torch.float64)
        n = torch.tensor([0.3, -0.25, -1.0], dtype=torch.float64)
        n = n / n.norm()
        r = rays(K, H, W)
        depth = -2.0 / (n.view(1, 3, 1, 1) * r).sum(1, keepdim=True)
        assert (depth > 0).all()
        normal = n.view(1, 3, 1, 1).expand(1, 3, H, W).contiguous()
        depth, normal, K = depth.to(device), normal.to(device), K.to(device)

        def loss(nrm, reduction="mean"):
            return nassd_ext.depth_normal_consistency(depth, nrm, K, beta=0.0, reduction=reduction)

        per_pixel = loss(normal, "none")
        assert float(per_pixel[..., 1:-1, 1:-1].max()) < 1e-4
        # Border pixels (3x3 neighbourhood outside the image) are left out.
        assert (per_pixel[..., 0, :] == 0).all() and (per_pixel[..., :, -1] == 0).all()
        right = float(loss(normal))
        assert right < 1e-4
        flipped = normal * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64,
                                        device=device).view(1, 3, 1, 1)
        fronto = torch.zeros_like(normal)
        fronto[:, 2] = -1
        for wrong in (flipped, fronto):
            assert float(loss(wrong)) > max(0.3, 1e3 * right)

    @pytest.mark.parametrize("case", ["nz_zero", "depth_zero", "normal_zero", "edge_on",
                                      "all_masked"])
    @pytest.mark.parametrize("reduction", REDUCTIONS)
    def test_edge_cases_finite(self, device, case, reduction):
        depth, normal, K, _ = make_inputs(2, 6, 7, torch.float32, device, seed=10, special=False)
        mask = None
        if case == "nz_zero":
            normal[:, 2] = 0
        elif case == "depth_zero":
            depth.zero_()
        elif case == "normal_zero":
            normal.zero_()
        elif case == "edge_on":
            r = rays(K.double().cpu(), 6, 7)
            normal = torch.cross(r, torch.randn(2, 3, 6, 7, dtype=torch.float64), dim=1)
            normal = normal.to(dtype=torch.float32, device=device)
        else:
            mask = torch.zeros(2, 1, 6, 7, dtype=torch.bool, device=device)
        depth.requires_grad_(True)
        normal.requires_grad_(True)
        out = nassd_ext.depth_normal_consistency(depth, normal, K, mask, reduction=reduction)
        grads = torch.autograd.grad(out, (depth, normal), torch.ones_like(out))
        assert torch.isfinite(out).all() and all(torch.isfinite(g).all() for g in grads)
        ref = reference.depth_normal_consistency(depth, normal, K, mask, reduction=reduction)
        torch.testing.assert_close(out, ref, **TOL[torch.float32])
        if case in ("normal_zero", "edge_on", "all_masked"):
            assert (out == 0).all()
            assert all((g == 0).all() for g in grads)

    @pytest.mark.parametrize("reduction", REDUCTIONS)
    def test_empty_batch(self, device, reduction):
        depth = torch.zeros(0, 1, 5, 6, device=device, requires_grad=True)
        normal = torch.zeros(0, 3, 5, 6, device=device, requires_grad=True)
        K = torch.zeros(0, 3, 3, device=device)
        out = nassd_ext.depth_normal_consistency(depth, normal, K, reduction=reduction)
        torch.testing.assert_close(out, reference.depth_normal_consistency(depth, normal, K,
                                                                          reduction=reduction))
        grads = torch.autograd.grad(out.sum(), (depth, normal))
        assert grads[0].shape == depth.shape and grads[1].shape == normal.shape

    def test_small_image_has_no_valid_pixel(self, device):
        depth, normal, K, _ = make_inputs(1, 2, 9, torch.float32, device, seed=11)
        assert float(nassd_ext.depth_normal_consistency(depth, normal, K)) == 0.0

    def test_bad_input(self, device):
        depth, normal, K, m = make_inputs(2, 5, 6, torch.float32, device, seed=12, mask="bool")
        f = nassd_ext.depth_normal_consistency
        with pytest.raises(ValueError, match="depth must be"):
            f(depth.expand(2, 2, 5, 6), normal, K)
        with pytest.raises(ValueError, match="normal must be"):
            f(depth, normal[:, :2], K)
        with pytest.raises(ValueError, match="normal must be"):
            f(depth, normal[:1], K)
        with pytest.raises(ValueError, match="K must have batch size"):
            f(depth, normal, K[:1])
        with pytest.raises(ValueError, match="K must be"):
            f(depth, normal, K[:, :2])
        with pytest.raises(TypeError, match="normal has dtype"):
            f(depth, normal.double(), K)
        with pytest.raises(ValueError, match="mask must be"):
            f(depth, normal, K, m[:, :, :4])
        with pytest.raises(ValueError, match="reduction"):
            f(depth, normal, K, reduction="max")
        bad_K = K.clone()
        bad_K[1, 0, 2] = float("nan")
        if device.type == "cpu":  # value checks read CPU tensors only (no sync on a GPU)
            with pytest.raises(ValueError, match="K has non-finite"):
                f(depth, normal, bad_K)
        with pytest.raises(ValueError, match="beta"):
            f(depth, normal, K, beta=-1.0)
        with pytest.raises(ValueError, match="eps"):
            f(depth, normal, K, eps=float("nan"))
        # The kernels' own guards, for direct dispatcher calls.
        with pytest.raises(RuntimeError, match="reduction"):
            torch.ops.nassd.depth_normal_consistency(depth, normal, K, None, 1.0, 1.0, 1e-3, "max")
        with pytest.raises(RuntimeError, match="normal must be"):
            torch.ops.nassd.depth_normal_consistency(depth, normal[:, :2], K)
        with pytest.raises(RuntimeError, match="grad must be"):
            torch.ops.nassd._depth_normal_consistency_backward(
                torch.ones(2, 2, 5, 5, device=device), depth, normal, K, None,
                torch.tensor(0, device=device), 1.0, 1.0, 1e-3, "none")
        with pytest.raises(RuntimeError, match="count must be"):
            torch.ops.nassd._depth_normal_consistency_backward(
                torch.tensor(1.0, device=device), depth, normal, K, None,
                torch.tensor(1.5, device=device), 1.0, 1.0, 1e-3, "mean")


@pytest.mark.parametrize("op", [nassd_ext.depth_normal_consistency,
                                reference.depth_normal_consistency], ids=["kernel", "reference"])
def test_edge_on_test_uses_the_unit_ray(device, op, fresh_seed):
    # A pixel is left out when |n.r^| < eps |n|, r^ = r / |r|. Off-centre pixels of a wide camera
    # have |r| up to ~1.6, so normals with eps / |r| <= |n.r^| < eps pass the test written
    # with r instead of r^: put normals in that band, below it and above it.
    gen = torch.Generator().manual_seed(fresh_seed)
    B, H, W, eps = 2, 11, 17, 0.1
    K = torch.tensor([[8.0, 0, 8.3], [0, 8.0, 4.7], [0, 0, 1]], dtype=torch.float64).repeat(B, 1, 1)
    r = rays(K, H, W)
    r_len = r.norm(dim=1, keepdim=True)
    rhat = r / r_len
    side = torch.nn.functional.normalize(torch.cross(rhat, torch.randn(B, 3, H, W, generator=gen,
                                                                       dtype=torch.float64), dim=1), dim=1)
    band = (r_len > 1.2) & (torch.rand(B, 1, H, W, generator=gen) < 0.5)
    below = ~band & (torch.rand(B, 1, H, W, generator=gen) < 0.3)
    # |n.r^| / |n|: mid-band (between eps / |r| and eps), half of eps / |r|, or 2 eps
    facing = torch.where(band, eps * (1 + 1 / r_len) / 2,
                         torch.where(below, eps / (2 * r_len), torch.full_like(r_len, 2 * eps)))
    length = 0.5 + torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    normal = length * (-facing * rhat + torch.sqrt(1 - facing ** 2) * side)
    depth = 1 + 4 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    loss = op(depth.to(device), normal.to(device), K.float().to(device), eps=eps,
              reduction="none").cpu()
    interior = torch.zeros(B, 1, H, W, dtype=torch.bool)
    interior[..., 1:-1, 1:-1] = True
    scored = (loss != 0).any(1, keepdim=True)
    assert band[interior].sum() > 10
    assert not scored[band | below].any(), "edge-on pixels (|n.r^| < eps |n|) must be left out"
    assert scored[interior & ~band & ~below].all()

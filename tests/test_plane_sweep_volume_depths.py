"""plane_sweep_volume on hypotheses that are no point in front of the camera (DESIGN §3.1).

A negative depth is behind the reference camera, and with q = w K_src X_src its projection
q_z = w z_src is positive exactly when the point is behind the source camera too: the
projection alone would sample the source there. Negative, zero and NaN depths sample nothing, in
the kernels and in the reference alike, forward and backward.
"""
import math

import pytest
import torch

import nassd_ext
from nassd_ext import reference

from test_plane_sweep_volume import make_case

# Plane 1 at minus its depth, plane 2 at 0, plane 3 at -0.0, plane 4 NaN; plane 5 keeps the
# depth that plane 1 negates (its mirror image, which samples the source).
_BAD_PLANES = (1, 2, 3, 4)


def _bad_depths(depths: torch.Tensor, per_pixel: bool, seed: int) -> torch.Tensor:
    depths = depths.clone()
    if per_pixel:
        g = torch.Generator().manual_seed(seed)
        pick = torch.rand(depths.shape, generator=g) < 0.5
        depths[pick.to(depths.device)] = -depths[pick.to(depths.device)]
        return depths
    depths[:, 5] = depths[:, 1]
    depths[:, 1] = -depths[:, 1]
    depths[:, 2], depths[:, 3], depths[:, 4] = 0.0, -0.0, math.nan
    return depths


@pytest.mark.parametrize("per_pixel", [False, True], ids=["planes", "per_pixel"])
@pytest.mark.parametrize("impl", [nassd_ext, reference], ids=["kernel", "reference"])
def test_negative_zero_and_nan_depths_sample_nothing(device, fresh_seed, impl, per_pixel):
    ref, src, K_ref, K_src, T, depths = make_case(fresh_seed, D=7, per_pixel=per_pixel,
                                                  device=device, dtype=torch.float64)
    bad = _bad_depths(depths, per_pixel, fresh_seed)
    src.requires_grad_()
    warped = impl.plane_sweep_volume(ref, src, K_ref, K_src, T, bad, mode="warp")
    if per_pixel:
        behind = (bad < 0)[:, None].expand_as(warped)
        assert bool((warped[behind] == 0).all())
        mirrored = impl.plane_sweep_volume(ref, src, K_ref, K_src, T, bad.abs(), mode="warp")
        assert bool((mirrored[behind] != 0).any())   # the same points in front do sample
    else:
        assert bool((warped[:, :, list(_BAD_PLANES)] == 0).all())
        assert bool((warped[:, :, 5] != 0).any())
    # The gradient to src flows from the sampled hypotheses only: zeroing the output gradient
    # of the others changes nothing.
    sampled = (bad > 0) if per_pixel else (bad > 0)[:, :, None, None]  # inf > 0; NaN > 0 fails
    grad = torch.randn_like(warped)
    (got,) = torch.autograd.grad(warped, src, grad, retain_graph=True)
    (want,) = torch.autograd.grad(warped, src, grad * sampled[:, None])
    torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-9)


@pytest.mark.parametrize("mode,groups", [("concat", 1), ("correlation", 2)])
def test_kernel_matches_reference_on_bad_depths(device, fresh_seed, mode, groups):
    ref, src, K_ref, K_src, T, depths = make_case(fresh_seed, D=7, device=device)
    bad = _bad_depths(depths, False, fresh_seed)
    torch.testing.assert_close(
        nassd_ext.plane_sweep_volume(ref, src, K_ref, K_src, T, bad, mode, groups),
        reference.plane_sweep_volume(ref, src, K_ref, K_src, T, bad, mode, groups),
        atol=1e-4, rtol=1e-4)

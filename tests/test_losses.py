"""Tests of the NAS losses (nassd.training.losses): terms, weights, masks, stage 2, ops switch, errors.

``test_consistency_fused_matches_reference`` runs the nassd_ext depth_normal_consistency CPU
kernel; everything else runs on the pure-torch reference.
"""
import pytest
import torch
import torch.nn.functional as F

import nassd_ext
from model_helpers import intrinsics
from nassd.training.losses import NASLoss, depth_mask, masked_smooth_l1
from nassd.models import MVDNetOutput

B, H, W = 2, 12, 16


def _sample(seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    depth_gt = 0.5 + 7.5 * torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    normal_gt = F.normalize(torch.randn(B, 3, H, W, generator=g, dtype=dtype), dim=1)
    out = MVDNetOutput(
        depth_init=(depth_gt + 0.8 * torch.randn(B, 1, H, W, generator=g, dtype=dtype)).requires_grad_(),
        depth=(depth_gt + 0.3 * torch.randn(B, 1, H, W, generator=g, dtype=dtype)).requires_grad_(),
        normal=F.normalize(normal_gt + 0.3 * torch.randn(B, 3, H, W, generator=g, dtype=dtype),
                           dim=1).detach().requires_grad_())
    return out, depth_gt, normal_gt, intrinsics(B, H, W, dtype=dtype)


def _huber(pred, target):
    return F.smooth_l1_loss(pred, target)


def test_terms_are_masked_huber_losses_with_the_paper_weights():
    out, depth_gt, normal_gt, K = _sample()
    depth_gt[0, 0, :3] = 0.0            # unknown
    depth_gt[0, 0, 3, :4] = float("nan")  # unknown
    depth_gt[1, 0, :2] = 9.0            # beyond D * mindepth = 8
    depth_gt[1, 0, 2, :5] = 0.3         # nearer than mindepth
    normal_gt[1, :, 5:7] = 0.0          # no ground-truth normal
    loss = NASLoss(mindepth=0.5, num_planes=16, ops="reference")
    terms = loss(out, depth_gt, normal_gt, K)
    mask = torch.isfinite(depth_gt) & (depth_gt >= 0.5) & (depth_gt <= 8.0)
    torch.testing.assert_close(terms["depth"], _huber(out.depth[mask], depth_gt[mask]))
    torch.testing.assert_close(terms["depth_init"], _huber(out.depth_init[mask], depth_gt[mask]))
    n_mask = (mask & (normal_gt != 0).any(1, keepdim=True)).expand(B, 3, H, W)
    torch.testing.assert_close(terms["normal"], _huber(out.normal[n_mask], normal_gt[n_mask]))
    assert terms["consistency"] == 0  # stage 1: off by default
    torch.testing.assert_close(terms["total"], terms["depth"] + 0.7 * terms["depth_init"]
                               + 3.0 * terms["normal"])
    terms["total"].backward()
    assert torch.isfinite(out.depth.grad).all()
    assert (out.depth.grad[~mask] == 0).all() and (out.depth.grad[mask] != 0).any()
    assert (out.normal.grad[~n_mask] == 0).all()


def test_a_fronto_parallel_normal_counts_as_known():
    # n = (0, 0, -1) has two components exactly 0; only the zero vector means "no normal".
    out, depth_gt, _, K = _sample()
    normal_gt = torch.zeros(B, 3, H, W)
    normal_gt[:, 2] = -1.0
    normal_gt[1, :, :4] = 0.0  # no ground-truth normal here
    terms = NASLoss(0.5, 16, ops="reference")(out, depth_gt, normal_gt, K)
    known = torch.ones(B, 1, H, W, dtype=torch.bool)
    known[1, :, :4] = False
    known = known.expand(B, 3, H, W)
    assert terms["normal"] > 0
    torch.testing.assert_close(terms["normal"], _huber(out.normal[known], normal_gt[known]))


def test_the_sweep_range_includes_both_ends():
    # mindepth <= Z_gt <= D * mindepth: ground truth exactly at either end counts.
    out, depth_gt, normal_gt, K = _sample()
    depth_gt.zero_()
    depth_gt[:, :, :2] = 8.0   # D * mindepth
    depth_gt[:, :, 5] = 0.5    # mindepth
    terms = NASLoss(0.5, 16, ops="reference")(out, depth_gt, normal_gt, K)
    known = depth_gt > 0
    assert known.sum() == B * 3 * W
    torch.testing.assert_close(terms["depth"], _huber(out.depth[known], depth_gt[known]))


def test_perfect_prediction_has_zero_loss():
    _, depth_gt, normal_gt, K = _sample()
    out = MVDNetOutput(depth_init=depth_gt.clone(), depth=depth_gt.clone(), normal=normal_gt.clone())
    terms = NASLoss(0.5, 16, ops="reference")(out, depth_gt, normal_gt, K)
    assert terms["total"].item() == 0.0


def test_empty_mask_gives_zero_not_nan():
    out, depth_gt, normal_gt, K = _sample()
    terms = NASLoss(0.5, 16, ops="reference")(out, torch.zeros_like(depth_gt), normal_gt, K)
    assert terms["total"].item() == 0.0
    terms["total"].backward()
    assert (out.depth.grad == 0).all()


def test_stage2_uses_the_refined_outputs_and_the_consistency_term():
    out, depth_gt, normal_gt, K = _sample()
    out.refined_depth = (out.depth.detach() + 0.1).requires_grad_()
    out.refined_normal = out.normal.detach().clone().requires_grad_()
    loss = NASLoss(0.5, 16, ops="reference")
    terms = loss(out, depth_gt, normal_gt, K)
    mask = depth_mask(depth_gt, 0.5, 8.0)
    torch.testing.assert_close(terms["depth"], masked_smooth_l1(out.refined_depth, depth_gt, mask))
    assert terms["depth_init"] == 0
    expected_c = nassd_ext.reference.depth_normal_consistency(
        out.refined_depth, out.refined_normal, K, mask=mask.float())
    torch.testing.assert_close(terms["consistency"], expected_c)
    assert terms["consistency"] > 0
    torch.testing.assert_close(terms["total"], terms["depth"] + 3.0 * terms["normal"]
                               + 0.1 * terms["consistency"])
    terms["total"].backward()
    assert out.refined_depth.grad.abs().sum() > 0 and out.depth.grad is None
    # Forced on in stage 1, off in stage 2.
    assert NASLoss(0.5, 16, consistency=True, ops="reference")(
        _sample()[0], depth_gt, normal_gt, K)["consistency"] > 0
    assert NASLoss(0.5, 16, consistency=False, ops="reference")(
        out, depth_gt, normal_gt, K)["consistency"] == 0


def test_without_normals():
    out, depth_gt, _, K = _sample()
    terms = NASLoss(0.5, 16, ops="reference")(out, depth_gt)
    assert terms["normal"] == 0 and terms["total"] > 0


def test_consistency_fused_matches_reference():
    """Needs the nassd_ext depth_normal_consistency CPU kernel."""
    out, depth_gt, normal_gt, K = _sample(dtype=torch.float64)
    out.refined_depth, out.refined_normal = out.depth, out.normal
    grads = {}
    for ops in ("reference", "fused"):
        terms = NASLoss(0.5, 16, ops=ops)(out, depth_gt, normal_gt, K)
        grads[ops] = (terms, *torch.autograd.grad(terms["total"], [out.depth, out.normal]))
    for a, b in zip(grads["fused"][1:], grads["reference"][1:]):
        torch.testing.assert_close(a, b)
    for name in grads["reference"][0]:
        torch.testing.assert_close(grads["fused"][0][name], grads["reference"][0][name])


def test_bad_arguments():
    out, depth_gt, normal_gt, K = _sample()
    loss = NASLoss(0.5, 16, ops="reference")
    with pytest.raises(ValueError, match="depth_gt"):
        loss(out, depth_gt[:, :, :-1], normal_gt, K)
    with pytest.raises(ValueError, match="normal_gt"):
        loss(out, depth_gt, normal_gt[:, :2], K)
    with pytest.raises(ValueError, match="ops"):
        NASLoss(ops="gpu")
    with pytest.raises(ValueError, match="consistency"):
        NASLoss(consistency="yes")
    with pytest.raises(ValueError, match="needs K"):
        NASLoss(consistency=True, ops="reference")(out, depth_gt, normal_gt)


def test_stage2_consistency_is_masked_to_the_valid_depth_range():
    # Ground truth outside [mindepth, D * mindepth] or unknown: L_c must skip those pixels too.
    out, depth_gt, normal_gt, K = _sample(seed=3)
    depth_gt[0, 0, :4] = 0.0
    depth_gt[1, 0, :, :5] = 9.0                        # beyond D * mindepth = 8
    depth_gt[1, 0, 6, 6:] = float("nan")
    out.refined_depth = (out.depth.detach() + 0.1).requires_grad_()
    out.refined_normal = out.normal.detach().clone().requires_grad_()
    terms = NASLoss(0.5, 16, lambda_z=0.0, lambda_n=0.0, ops="reference")(out, depth_gt,
                                                                          normal_gt, K)
    mask = torch.isfinite(depth_gt) & (depth_gt >= 0.5) & (depth_gt <= 8.0)
    expected = nassd_ext.reference.depth_normal_consistency(
        out.refined_depth, out.refined_normal, K, mask=mask.float())
    unmasked = nassd_ext.reference.depth_normal_consistency(out.refined_depth, out.refined_normal, K)
    assert not torch.isclose(expected, unmasked, rtol=1e-3)
    torch.testing.assert_close(terms["consistency"], expected)

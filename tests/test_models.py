"""Tests of the NAS networks (nassd.models): shapes, switches, equivalences, training, errors.

Sizes: H and W must be multiples of 4 (features at 1/4 resolution); NNet needs >= 8 planes.
``test_fused_matches_reference`` runs the nassd_ext CPU kernels; everything else runs the
pure-torch reference ops.
"""
import copy

import pytest
import torch
import torch.nn.functional as F

from model_helpers import TINY, intrinsics, plane_scene, random_inputs, single_thread, tiny_mvdnet
from nassd.training.losses import NASLoss
from nassd.models import (ConsistencyModule, MVDNet, NASModel, NormalHead, plane_depths,
                          scale_intrinsics, soft_argmin_depth, upsample_to_image,
                          voxel_coordinates)

_single_thread = pytest.fixture(scope="module", autouse=True)(single_thread)


def _grads(model):
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _loss(out):
    # Touches every output, so every parameter gets a gradient.
    return out.depth.mean() + 0.5 * out.depth_init.mean() + (out.normal * torch.linspace(
        -1, 1, out.normal.numel(), dtype=out.normal.dtype).view_as(out.normal)).sum()


# --- building blocks -----------------------------------------------------------------------------
def test_plane_depths_are_dpsnet_planes():
    d = plane_depths(8, 0.5, batch=2)
    assert d.shape == (2, 8) and torch.isinf(d[:, 0]).all()
    torch.testing.assert_close(d[0, 1:], 0.5 * 8 / torch.arange(1, 8, dtype=torch.float32))


def test_scale_intrinsics_divides_focal_lengths_and_principal_point():
    # An off-centre principal point: a sideways camera motion never exercises cx, cy.
    K = torch.tensor([[[480.0, 0.0, 200.0], [0.0, 360.0, 100.0], [0.0, 0.0, 1.0]]])
    expected = torch.tensor([[[120.0, 0.0, 50.0], [0.0, 90.0, 25.0], [0.0, 0.0, 1.0]]])
    torch.testing.assert_close(scale_intrinsics(K, 4), expected)
    assert K[0, 0, 2] == 200.0  # the input is not changed


def test_voxel_coordinates_by_hand_with_unequal_focal_lengths():
    # r = ((u - cx) / fx, (v - cy) / fy), w / w_max: each axis with its own focal length.
    K = torch.tensor([[[40.0, 0.0, 5.0], [0.0, 20.0, 2.0], [0.0, 0.0, 1.0]]])
    depths = torch.tensor([[float("inf"), 4.0, 2.0]])
    c = voxel_coordinates(depths, K, 4, 6)
    u, v = torch.arange(6.0), torch.arange(4.0)
    torch.testing.assert_close(c[0, 0, 1], ((u - 5) / 40).expand(4, 6))
    torch.testing.assert_close(c[0, 1, 1], ((v - 2) / 20).view(4, 1).expand(4, 6))
    torch.testing.assert_close(c[0, 2, :, 0, 0], torch.tensor([0.0, 0.5, 1.0]))


def test_voxel_coordinates_are_finite_and_projective():
    K = intrinsics(1, 8, 12)
    depths = plane_depths(8, 0.5)
    c = voxel_coordinates(depths, K, 8, 12)
    assert c.shape == (1, 3, 8, 8, 12) and torch.isfinite(c).all()
    # (X/Z, Y/Z) of pixel (u, v) is K^-1 (u, v, 1); the third channel is w / w_max = k / (D-1).
    u, v = 5, 2
    torch.testing.assert_close(c[0, 0, 3, v, u], (u - K[0, 0, 2]) / K[0, 0, 0])
    torch.testing.assert_close(c[0, 1, 3, v, u], (v - K[0, 1, 2]) / K[0, 1, 1])
    torch.testing.assert_close(c[0, 2, :, 0, 0], torch.arange(8.0) / 7)


def test_upsample_to_image_follows_pixel_convention():
    # Feature pixel i sits on image pixel 4i: a ramp f(i) = i reads v / 4 at image pixel v.
    ramp = torch.arange(5.0).view(1, 1, 1, 5).expand(1, 1, 3, 5)
    up = upsample_to_image(ramp, 4)
    assert up.shape == (1, 1, 12, 20)
    torch.testing.assert_close(up[0, 0, 0, :17], torch.arange(17.0) / 4)
    torch.testing.assert_close(up[0, 0, 0, 16:], torch.full((4,), 4.0))  # border repeated


def test_soft_argmin_of_a_peaked_cost_is_the_plane_depth():
    depths = plane_depths(8, 0.5)
    cost = torch.full((1, 1, 8, 2, 3), -50.0)
    cost[:, :, 3] = 50.0
    depth, prob = soft_argmin_depth(cost, depths, 4, return_probability=True)
    assert depth.shape == (1, 1, 8, 12) and prob.shape == (1, 8, 8, 12)
    torch.testing.assert_close(depth, torch.full_like(depth, 0.5 * 8 / 3))
    cost = torch.full((1, 1, 8, 2, 3), -50.0)
    cost[:, :, 0] = 50.0  # all mass on the plane at infinity: large but finite
    assert torch.isfinite(soft_argmin_depth(cost, depths, 4)[0]).all()


# --- MVDNet ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("height,width,views,planes", [(32, 48, 1, 8), (48, 32, 2, 16),
                                                       (36, 44, 2, 24)])
def test_output_shapes(height, width, views, planes):
    model = tiny_mvdnet(num_planes=planes, ops="reference")
    ref, src, K, T = random_inputs(2, views, height, width)
    out = model(ref, src, K, T, return_probability=True)
    for name in ("depth_init", "depth"):
        d = getattr(out, name)
        assert d.shape == (2, 1, height, width) and d.dtype == torch.float32
        assert torch.isfinite(d).all() and (d > 0).all()
    assert out.normal.shape == (2, 3, height, width)
    torch.testing.assert_close(out.normal.norm(dim=1), torch.ones(2, height, width))
    assert out.probability.shape == (2, planes, height, width)
    torch.testing.assert_close(out.probability.sum(1), torch.ones(2, height, width))
    assert out.refined_depth is None and out.refined_normal is None


def test_end_to_end_training_step_and_eval():
    model = tiny_mvdnet(ops="reference")
    ref, src, K, T = random_inputs(1, 2, 32, 32)
    depth_gt = torch.rand(1, 1, 32, 32) * 4 + 0.5
    normal_gt = F.normalize(torch.randn(1, 3, 32, 32), dim=1)
    terms = NASLoss(0.5, 16, ops="reference")(model(ref, src, K, T), depth_gt, normal_gt, K)
    terms["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    model.eval()
    with torch.no_grad():
        out = model(ref, src, K, T)
    assert torch.isfinite(out.depth).all() and out.normal is not None


def test_a_source_view_given_twice_equals_it_given_once():
    # The per-view costs and NNet features are averaged over the source views, not summed.
    model = tiny_mvdnet(num_planes=8, ops="reference").eval()
    ref, src, K, T = random_inputs(1, 1, 32, 32)
    with torch.no_grad():
        once = model(ref, src, K, T, return_probability=True)
        twice = model(ref, src.repeat(1, 2, 1, 1, 1), K, T.repeat(1, 2, 1, 1),
                      return_probability=True)
    for name in ("depth_init", "depth", "normal", "probability"):
        torch.testing.assert_close(getattr(twice, name), getattr(once, name), msg=name)


def test_the_order_of_the_source_views_does_not_matter():
    # Each pose goes with its own image: permuting views and poses together changes nothing.
    model = tiny_mvdnet(num_planes=8, ops="reference").eval()
    ref, src, K, T = random_inputs(1, 2, 32, 32)
    with torch.no_grad():
        forward = model(ref, src, K, T)
        backward = model(ref, src.flip(1), K, T.flip(1))
    for name in ("depth_init", "depth", "normal"):
        torch.testing.assert_close(getattr(backward, name), getattr(forward, name), msg=name)


def test_depth_init_is_the_cost_before_context_aggregation():
    # Z_1 is the soft-argmin of the aggregated cost, Z_2 that of the context stage's output.
    model = tiny_mvdnet(num_planes=8, ops="reference").eval()
    seen = []
    model.context.register_forward_hook(lambda module, args, out: seen.append((args[0], out)))
    ref, src, K, T = random_inputs(1, 2, 32, 32)
    with torch.no_grad():
        out = model(ref, src, K, T)
    (cost, refined), = seen
    depths = model.plane_depths(1)
    torch.testing.assert_close(out.depth_init, soft_argmin_depth(cost, depths, 4, "reference")[0])
    torch.testing.assert_close(out.depth, soft_argmin_depth(refined, depths, 4, "reference")[0])
    assert not torch.allclose(out.depth_init, out.depth)


def test_without_nnet_and_correlation_volume():
    model = tiny_mvdnet(ops="reference", with_nnet=False, cost_mode="correlation", groups=4)
    ref, src, K, T = random_inputs(1, 2, 32, 32)
    out = model(ref, src, K, T)
    assert out.normal is None and out.depth.shape == (1, 1, 32, 32)


def test_authors_dilations_selectable():
    from nassd.models import AUTHORS_DILATIONS
    model = tiny_mvdnet(ops="reference", nnet_dilations=AUTHORS_DILATIONS)
    assert model.nnet.slices.dilations == [1, 2, 4, 8, 16, 1, 1]
    assert tiny_mvdnet(ops="reference").nnet.slices.dilations == [1, 2, 4, 6, 8, 1, 1]


@pytest.mark.parametrize("checkpoint", [False, True])
def test_fused_matches_reference(checkpoint):
    """Needs the nassd_ext CPU kernels (plane_sweep_volume, slice_net, normalized_slice_sum)."""
    ref, src, K, T = random_inputs(1, 2, 32, 32, dtype=torch.float64)
    results = {}
    for ops in ("reference", "fused"):
        model = tiny_mvdnet(num_planes=8, ops=ops, checkpoint=checkpoint and ops == "fused").double()
        out = model(ref, src, K, T, return_probability=True)
        _loss(out).backward()
        results[ops] = (out, _grads(model))
    (out_r, grad_r), (out_f, grad_f) = results["reference"], results["fused"]
    for name in ("depth_init", "depth", "normal", "probability"):
        torch.testing.assert_close(getattr(out_f, name), getattr(out_r, name), atol=1e-9, rtol=1e-8)
    assert grad_f.keys() == grad_r.keys()
    for name in grad_r:
        torch.testing.assert_close(grad_f[name], grad_r[name], atol=1e-8, rtol=1e-7, msg=name)


def test_checkpointing_gives_the_same_gradients_and_state():
    ref, src, K, T = random_inputs(1, 2, 32, 32)
    results = {}
    for checkpoint in (False, True):
        model = tiny_mvdnet(num_planes=8, ops="reference", checkpoint=checkpoint)
        out = model(ref, src, K, T)
        _loss(out).backward()
        results[checkpoint] = (out, _grads(model), {k: v.clone() for k, v in model.state_dict().items()})
    (out0, g0, s0), (out1, g1, s1) = results[False], results[True]
    torch.testing.assert_close(out1.depth, out0.depth)
    torch.testing.assert_close(out1.normal, out0.normal)
    assert g0.keys() == g1.keys() and len(g0) == len(list(model.parameters()))
    for name in g0:
        torch.testing.assert_close(g1[name], g0[name], atol=1e-5, rtol=1e-4, msg=name)
    # BatchNorm running statistics count the batch once, not again in the recomputation.
    for name in s0:
        torch.testing.assert_close(s1[name], s0[name], msg=name)


def test_checkpointed_features_keep_nothing_but_their_output_until_backward():
    from torch.multiprocessing.reductions import StorageWeakRef
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_leaves

    from nassd.models.features import SPPFeatureExtractor

    class Made(TorchDispatchMode):  # weak references to every storage the forward makes
        def __init__(self):
            super().__init__()
            self.storages = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            self.storages += [StorageWeakRef(t.untyped_storage()) for t in tree_leaves(out)
                              if isinstance(t, torch.Tensor)]
            return out

    image = torch.rand(1, 3, 64, 64)
    alive = {}
    for checkpoint in (False, True):
        torch.manual_seed(0)
        features = SPPFeatureExtractor(8, 4, (1, 1, 1, 1), checkpoint=checkpoint).train()
        made = Made()
        with made:
            out = features(image)
        # Besides the output, the parameters and buffers (BatchNorm updates its own in place).
        kept = {StorageWeakRef(t.untyped_storage()) for t in
                [out, *features.parameters(), *features.buffers()]}
        alive[checkpoint] = len({r for r in made.storages if not r.expired()} - kept)
        out.sum().backward()  # the graph still backpropagates to every parameter
        assert all(p.grad is not None for p in features.parameters())
    assert alive[True] == 0 < alive[False], alive


def test_bf16_autocast_runs_end_to_end():
    model = tiny_mvdnet(num_planes=8, ops="reference", checkpoint=True)
    ref, src, K, T = random_inputs(1, 1, 32, 32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(ref, src, K, T)
        terms = NASLoss(0.5, 8, ops="reference")(out, torch.full((1, 1, 32, 32), 2.0),
                                                  F.normalize(torch.randn(1, 3, 32, 32), dim=1), K)
    terms["total"].backward()
    assert out.depth.dtype == torch.float32 and out.normal.dtype == torch.float32
    assert torch.isfinite(out.depth).all() and torch.isfinite(out.normal).all()
    assert torch.isfinite(terms["total"]) and all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_adam_steps_fit_a_textured_plane():
    """An overfit check on an exactly rendered two-view scene: the loss must drop."""
    ref, src, K, T, depth_gt, normal_gt = plane_scene()
    model = tiny_mvdnet(ops="reference")
    loss = NASLoss(model.mindepth, model.num_planes, ops="reference")
    optim = torch.optim.Adam(model.parameters(), lr=1e-3)
    with torch.no_grad():
        first = loss(model(ref, src, K, T), depth_gt, normal_gt, K)
    for _ in range(12):
        terms = loss(model(ref, src, K, T), depth_gt, normal_gt, K)
        optim.zero_grad()
        terms["total"].backward()
        optim.step()
    with torch.no_grad():
        last = loss(model(ref, src, K, T), depth_gt, normal_gt, K)
    assert last["total"] < 0.5 * first["total"]
    assert last["depth"] < first["depth"] and last["normal"] < first["normal"]


# --- NNet head on its own -------------------------------------------------------------------------
def test_normal_head_on_a_plain_volume():
    torch.manual_seed(0)
    head = NormalHead(in_channels=5, channels=8, widths=(8,) * 6, ops="reference")
    volume = torch.randn(2, 5, 16, 6, 10, requires_grad=True)
    depths = plane_depths(16, 1.0, batch=2)
    K = intrinsics(2, 6, 10)
    normal = head(volume, depths, K, out_factor=4)
    assert normal.shape == (2, 3, 24, 40)
    torch.testing.assert_close(normal.norm(dim=1), torch.ones(2, 24, 40))
    normal[:, 2].sum().backward()
    assert volume.grad is not None and volume.grad.abs().sum() > 0
    assert head(volume, depths, K).shape == (2, 3, 6, 10)
    with pytest.raises(ValueError, match="at least 8 planes"):
        head(volume[:, :, :4], depths[:, :4], K)
    with pytest.raises(ValueError, match="5 channels"):
        head(volume[:, :4], depths, K)
    with pytest.raises(ValueError, match="depths"):
        head(volume, depths[:, :8], K)


# --- stage 2 ---------------------------------------------------------------------------------------
def test_consistency_module_starts_as_identity_on_any_size():
    module = ConsistencyModule(max_depth=8.0, base=4, levels=3)
    depth = torch.rand(1, 1, 13, 22) + 1
    normal = F.normalize(torch.randn(1, 3, 13, 22), dim=1)
    d, n = module(depth, normal)
    torch.testing.assert_close(d, depth)
    torch.testing.assert_close(n, normal)


def test_consistency_residual_moves_depth_by_max_depth_times_the_output():
    # depth' = depth + max_depth * r_0, normal' = normalize(normal + r_1:4): with the output
    # layer's weights zero, r is its bias at every pixel.
    module = ConsistencyModule(max_depth=8.0, base=4, levels=2)
    with torch.no_grad():
        module.out.bias.copy_(torch.tensor([0.05, 0.1, -0.2, 0.3]))
    depth = torch.rand(1, 1, 12, 20) + 1
    normal = F.normalize(torch.randn(1, 3, 12, 20), dim=1)
    d, n = module(depth, normal)
    torch.testing.assert_close(d, depth + 8.0 * 0.05)
    torch.testing.assert_close(n, F.normalize(normal + torch.tensor([0.1, -0.2, 0.3]).view(1, 3, 1, 1),
                                              dim=1))


def _trained_consistency_module(levels=2):
    # Random output weights, so the residual depends on the input (an untrained one is zero).
    torch.manual_seed(0)
    module = ConsistencyModule(max_depth=8.0, base=4, levels=levels)
    torch.nn.init.normal_(module.out.weight, std=0.1)
    return module


def test_consistency_module_sees_depth_relative_to_max_depth():
    # It reads depth / max_depth and adds max_depth * r_0: scaling the depth and max_depth
    # together scales the refined depth and leaves the normal.
    module = _trained_consistency_module()
    scaled = copy.deepcopy(module)
    scaled.max_depth = 20.0
    depth = 6 * torch.rand(1, 1, 12, 20) + 1
    normal = F.normalize(torch.randn(1, 3, 12, 20), dim=1)
    d, n = module(depth, normal)
    d_scaled, n_scaled = scaled(2.5 * depth, normal)
    torch.testing.assert_close(d_scaled, 2.5 * d)
    torch.testing.assert_close(n_scaled, n)


def test_consistency_module_pads_by_replicating_the_last_row_and_column():
    # 13x22 with 3 levels is padded to 16x24 (replicate) and cropped back.
    module = _trained_consistency_module(levels=3)
    depth = 6 * torch.rand(1, 1, 13, 22) + 1
    normal = F.normalize(torch.randn(1, 3, 13, 22), dim=1)
    d, n = module(depth, normal)
    pad = (0, 2, 0, 3)
    d_padded, n_padded = module(F.pad(depth, pad, mode="replicate"),
                                F.pad(normal, pad, mode="replicate"))
    torch.testing.assert_close(d, d_padded[..., :13, :22])
    torch.testing.assert_close(n, n_padded[..., :13, :22])


def test_nas_model_stage2_refines_and_trains_only_the_consistency_module():
    model = NASModel.build(stage=2, consistency_base=4, consistency_levels=2, num_planes=8,
                           ops="reference", **TINY)
    assert model.stage == 2
    model.train()
    assert not model.mvdnet.training and model.consistency.training
    ref, src, K, T = random_inputs(1, 1, 32, 32)
    out = model(ref, src, K, T)
    assert out.refined_depth.shape == (1, 1, 32, 32) and out.refined_normal.shape == (1, 3, 32, 32)
    torch.testing.assert_close(out.refined_depth, out.depth)  # zero-initialised residual
    terms = NASLoss(0.5, 8, ops="reference")(out, torch.full((1, 1, 32, 32), 2.0),
                                             F.normalize(torch.randn(1, 3, 32, 32), dim=1), K)
    assert terms["consistency"] > 0
    terms["total"].backward()
    assert all(p.grad is None for p in model.mvdnet.parameters())
    assert model.consistency.out.weight.grad.abs().sum() > 0
    assert {id(p) for p in model.trainable_parameters()} == {id(p) for p in model.consistency.parameters()}
    stage1 = NASModel.build(stage=1, num_planes=8, ops="reference", **TINY)
    assert stage1.stage == 1 and stage1(ref, src, K, T).refined_depth is None


@pytest.mark.parametrize("efficient", [False, True])
def test_nas_model_normals_only_trains_nnet_and_keeps_the_depth(efficient):
    torch.manual_seed(13)
    model = NASModel.build(num_planes=8, ops="reference", efficient=efficient,
                           checkpoint=efficient, normals_only=True, **TINY)
    full = NASModel.build(num_planes=8, ops="reference", efficient=efficient,
                          checkpoint=efficient, **TINY)
    full.load_state_dict(model.state_dict())
    model.train()
    assert not model.mvdnet.features.training and model.mvdnet.nnet.training
    ref, src, K, T = random_inputs(2, 2, 36, 44)
    out = model(ref, src, K, T)
    # Eval-mode BatchNorm outside NNet: the depth is that of the whole model in eval mode.
    with torch.no_grad():
        expected = full.eval()(ref, src, K, T)
    torch.testing.assert_close(out.depth, expected.depth)
    torch.testing.assert_close(out.depth_init, expected.depth_init)
    assert not out.depth.requires_grad and out.normal.requires_grad
    out.normal.square().sum().backward()
    nnet = {id(p) for p in model.mvdnet.nnet.parameters()}
    assert {id(p) for p in model.trainable_parameters()} == nnet
    assert all(p.grad is None for p in model.parameters() if id(p) not in nnet)
    assert all(p.grad is not None for p in model.mvdnet.nnet.parameters())
    with pytest.raises(ValueError, match="normals_only trains NNet of a stage-1 model"):
        NASModel.build(stage=2, num_planes=8, ops="reference", normals_only=True, **TINY)
    with pytest.raises(ValueError, match="normals_only"):
        NASModel.build(num_planes=8, ops="reference", normals_only=True, with_nnet=False, **TINY)


# --- errors ----------------------------------------------------------------------------------------
def _bad(case):
    ref, src, K, T = random_inputs(1, 2, 32, 32)
    if case == "ref_shape":
        ref = ref[:, :2]
    elif case == "ref_size":
        ref, src = ref[..., :30], src[..., :30]
    elif case == "src_shape":
        src = src[:, :, :, :16]
    elif case == "src_batch":
        src = src.expand(2, -1, -1, -1, -1)
    elif case == "K_shape":
        K = K[:, :2]
    elif case == "K_singular":
        K = K.clone()
        K[:, 0, 0] = 0
    elif case == "K_nan":
        K = K.clone()
        K[:, 0, 2] = float("nan")
    elif case == "pose_shape":
        T = T[:, :1]
    elif case == "pose_nan":
        T = T.clone()
        T[0, 1, 0, 3] = float("nan")
    elif case == "pose_inf":
        T = T.clone()
        T[0, 0, 1, 1] = float("inf")
    return ref, src, K, T


@pytest.mark.parametrize("case,match", [
    ("ref_shape", "ref_image"), ("ref_size", "multiples of 4"), ("src_shape", "src_images"),
    ("src_batch", "src_images"), ("K_shape", "K must be"), ("K_singular", "K is not invertible"),
    ("K_nan", "K has non-finite"), ("pose_shape", "src_T_ref"), ("pose_nan", "src_T_ref"),
    ("pose_inf", "src_T_ref")])
def test_bad_inputs_raise_value_errors_naming_the_argument(case, match):
    model = tiny_mvdnet(num_planes=8, ops="reference")
    with pytest.raises(ValueError, match=match):
        model(*_bad(case))


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="ops"):
        MVDNet(ops="cuda")
    with pytest.raises(ValueError, match="num_planes"):
        MVDNet(num_planes=4)
    with pytest.raises(ValueError, match="groups"):
        MVDNet(cost_mode="correlation", groups=5)
    with pytest.raises(ValueError, match="cost_mode"):
        MVDNet(cost_mode="sad")

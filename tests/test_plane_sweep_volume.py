"""nassd_ext.plane_sweep_volume: the kernels against the pure-torch reference (DESIGN §3.1).

One class over devices x dtypes x layouts, on random camera geometry chosen so that every case
mixes samples inside the source image, outside it and behind the source camera; float64
gradcheck; opcheck and torch.compile; edge cases; argument errors; and the geometry on real
DeMoN frames.
"""
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import nassd_ext
from nassd_ext import reference

from conftest import HAS_CUDA, TOL, noncontiguous
from data_helpers import mean_abs_error, warp_to_reference
from sample_data import DEMON_SAMPLES, demon_scenes

MODES = [("concat", 1), ("warp", 1), ("correlation", 1), ("correlation", 2), ("correlation", 4)]
MODE_IDS = ["concat", "warp", "corr1", "corr2", "corr4"]
DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]
SEEDS = (0, 1, 2)


def _rotation(axis_angle: torch.Tensor) -> torch.Tensor:
    """(B,3) axis-angle -> (B,3,3) rotation matrices (exp of the skew matrix)."""
    x, y, z = axis_angle.unbind(1)
    o = torch.zeros_like(x)
    skew = torch.stack([o, -z, y, z, o, -x, -y, x, o], 1).view(-1, 3, 3)
    return torch.linalg.matrix_exp(skew)


def make_case(seed, B=2, C=8, H=7, W=13, Hs=9, Ws=11, D=7, per_pixel=False, device="cpu",
              dtype=torch.float32, geometry_dtype=None):
    """Features and a random camera pair: small rotations, translations that push near planes out
    of the image and (z < 0) behind the source camera, K with the principal point near the centre.

    Plane depths: the plane at infinity, then uniform in inverse depth from 5 m to 0.12 m.
    Per-pixel depths: random in [0.12, 8] m with some pixels at infinity.
    """
    g = torch.Generator().manual_seed(seed)
    geometry_dtype = geometry_dtype or (torch.float64 if dtype == torch.float64 else torch.float32)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    def intrinsics(h, w):
        f = (0.8 + 0.4 * rand(B)) * w
        K = torch.zeros(B, 3, 3, dtype=torch.float64)
        K[:, 0, 0], K[:, 1, 1] = f, f * (0.95 + 0.1 * rand(B))
        K[:, 0, 2] = (w - 1) / 2 + (rand(B) - 0.5)
        K[:, 1, 2] = (h - 1) / 2 + (rand(B) - 0.5)
        K[:, 2, 2] = 1
        return K

    ref = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    src = torch.randn(B, C, Hs, Ws, generator=g, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    T[:, :3, :3] = _rotation(0.15 * (rand(B, 3) - 0.5))
    T[:, 0, 3] = 0.4 * (rand(B) - 0.5)
    T[:, 1, 3] = 0.2 * (rand(B) - 0.5)
    T[:, 2, 3] = -0.25 - 0.2 * rand(B)  # the source camera is behind: near points fall behind it
    if per_pixel:
        depths = 1 / (1 / 8 + (1 / 0.12 - 1 / 8) * rand(B, D, H, W))
        depths[rand(B, D, H, W) < 0.1] = math.inf
    else:
        inverse = torch.linspace(1 / 5, 1 / 0.12, D - 1, dtype=torch.float64)
        inverse = inverse * (0.9 + 0.2 * rand(B, 1))
        depths = torch.cat([torch.full((B, 1), math.inf, dtype=torch.float64), 1 / inverse], 1)
    feats = [t.to(device, dtype) for t in (ref, src)]
    geom = [t.to(device, geometry_dtype) for t in (intrinsics(H, W), intrinsics(Hs, Ws), T, depths)]
    return feats + geom


def _cases():
    for mode, groups in MODES:
        for per_pixel in (False, True):
            yield mode, groups, per_pixel


class TestPlaneSweepVolume:
    @pytest.mark.parametrize("contiguous", [True, False], ids=["contiguous", "strided"])
    @pytest.mark.parametrize("dtype", DTYPES, ids=str)
    def test_forward_matches_reference(self, device, dtype, contiguous):
        for seed in SEEDS:
            for mode, groups, per_pixel in _cases():
                inputs = make_case(seed, per_pixel=per_pixel, device=device, dtype=dtype)
                if not contiguous:
                    inputs = [noncontiguous(t) for t in inputs]
                out = nassd_ext.plane_sweep_volume(*inputs, mode=mode, groups=groups)
                # Half and bfloat16 against the float32 reference on the same values.
                ref_inputs = [t.float() if dtype in (torch.float16, torch.bfloat16) else t
                              for t in inputs[:2]] + inputs[2:]
                expected = reference.plane_sweep_volume(*ref_inputs, mode=mode, groups=groups)
                assert out.dtype == dtype and out.shape == expected.shape
                torch.testing.assert_close(out.to(expected.dtype), expected, **TOL[dtype],
                                           msg=lambda m: f"{mode} G={groups} seed={seed} "
                                                         f"per_pixel={per_pixel}: {m}")

    @pytest.mark.parametrize("contiguous", [True, False], ids=["contiguous", "strided"])
    @pytest.mark.parametrize("dtype", DTYPES, ids=str)
    def test_backward_matches_reference(self, device, dtype, contiguous):
        low = dtype in (torch.float16, torch.bfloat16)
        for seed in SEEDS[:2]:
            for mode, groups, per_pixel in _cases():
                inputs = make_case(seed, per_pixel=per_pixel, device=device, dtype=dtype)
                if not contiguous:
                    inputs = [noncontiguous(t) for t in inputs]
                ref, src = (t.detach().requires_grad_() for t in inputs[:2])
                out = nassd_ext.plane_sweep_volume(ref, src, *inputs[2:], mode=mode, groups=groups)
                upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed))
                upstream = upstream.to(device, dtype)
                grad_ref, grad_src = torch.autograd.grad(out, (ref, src), upstream)

                ref32, src32 = ((t.detach().float() if low else t.detach()).requires_grad_()
                                for t in inputs[:2])
                expected = reference.plane_sweep_volume(ref32, src32, *inputs[2:], mode=mode,
                                                        groups=groups)
                exp_ref, exp_src = torch.autograd.grad(expected, (ref32, src32),
                                                       upstream.to(expected.dtype),
                                                       allow_unused=True)
                if exp_ref is None:  # warp: ref does not enter the output
                    exp_ref = torch.zeros_like(ref32)
                for got, want, name in ((grad_ref, exp_ref, "ref"), (grad_src, exp_src, "src")):
                    assert got.dtype == dtype and got.shape == want.shape
                    torch.testing.assert_close(got.to(want.dtype), want, **TOL[dtype],
                                               msg=lambda m: f"grad {name}, {mode} G={groups} "
                                                             f"seed={seed} per_pixel={per_pixel}: {m}")

    @pytest.mark.parametrize("per_pixel", [False, True], ids=["planes", "per_pixel"])
    @pytest.mark.parametrize("mode,groups", MODES, ids=MODE_IDS)
    def test_gradcheck(self, device, mode, groups, per_pixel):
        inputs = make_case(3, B=2, C=4, H=2, W=3, Hs=3, Ws=4, D=2, per_pixel=per_pixel,
                           device=device, dtype=torch.float64)
        ref, src = (t.requires_grad_() for t in inputs[:2])

        def fn(ref, src):
            return nassd_ext.plane_sweep_volume(ref, src, *inputs[2:], mode=mode, groups=groups)

        assert torch.autograd.gradcheck(fn, (ref, src))

    @pytest.mark.parametrize("requires_grad", [False, True])
    @pytest.mark.parametrize("mode,groups", [("concat", 1), ("warp", 1), ("correlation", 2)],
                             ids=["concat", "warp", "corr2"])
    def test_opcheck(self, device, mode, groups, requires_grad):
        inputs = make_case(4, C=4, H=4, W=5, Hs=5, Ws=6, D=3, device=device)
        inputs[0].requires_grad_(requires_grad)
        inputs[1].requires_grad_(requires_grad)
        torch.library.opcheck(torch.ops.nassd.plane_sweep_volume, (*inputs, mode, groups))
        if not requires_grad:
            out = torch.ops.nassd.plane_sweep_volume(*inputs, mode, groups)
            torch.library.opcheck(torch.ops.nassd._plane_sweep_volume_backward,
                                  (torch.randn_like(out), *inputs, mode, groups))

    def test_compile(self, device):
        inputs = make_case(5, C=4, H=5, W=6, Hs=6, Ws=7, D=4, device=device)
        geometry = inputs[2:]

        def cost(ref, src):
            vol = nassd_ext.plane_sweep_volume(ref, src, *geometry, mode="correlation", groups=2)
            return (vol * vol).sum()

        compiled = torch.compile(cost, fullgraph=True, backend="aot_eager")
        results = []
        for fn in (cost, compiled):
            ref, src = (t.detach().requires_grad_() for t in inputs[:2])
            loss = fn(ref, src)
            loss.backward()
            results.append((loss.detach(), ref.grad, src.grad))
        for eager, comp in zip(*results):
            torch.testing.assert_close(comp, eager)

    def test_geometry_covers_all_cases(self, device):
        # The random cases above mix samples inside, outside and behind the source camera.
        ref, src, K_ref, K_src, T, depths = make_case(0, device=device, dtype=torch.float64)
        x, y, valid = reference.source_coordinates(K_ref, K_src, T, depths, 7, 13)
        inside = valid & (x > -1) & (x < 11) & (y > -1) & (y < 9)
        for name, frac in (("behind", (~valid).double().mean()), ("inside", inside.double().mean()),
                           ("outside", (valid & ~inside).double().mean())):
            assert 0.02 < frac < 0.95, f"fraction {name} = {frac:.3f}"

    def test_identity_pose_copies_source(self, device):
        # Same camera, no motion: every plane samples src at the reference pixel itself.
        ref, src, K_ref, _, T, depths = make_case(6, Hs=7, Ws=13, device=device)
        T = torch.eye(4, device=device).expand_as(T)
        out = nassd_ext.plane_sweep_volume(ref, src, K_ref, K_ref, T, depths, mode="warp")
        torch.testing.assert_close(out, src.unsqueeze(2).expand_as(out), atol=1e-5, rtol=1e-5)

    @pytest.mark.parametrize("mode,groups", MODES[:3], ids=MODE_IDS[:3])
    def test_edge_cases_are_finite(self, device, mode, groups):
        ref, src, K_ref, K_src, T, _ = make_case(7, device=device)
        B, C = ref.shape[:2]
        cases = {
            # Plane at infinity only; a plane at depth 0 (1/z = inf); huge and tiny depths;
            # a plane through the source camera centre (q2 = 0).
            "extreme depths": (T, torch.tensor([[math.inf, 0.0, 1e-30, 1e30, 0.35]] * B,
                                               device=device)),
            "behind the source camera": (_translated(T, 0.0, 0.0, -100.0), torch.ones(B, 3, device=device)),
            "outside the source image": (_translated(T, 1e3, 0.0, 0.0), torch.ones(B, 3, device=device)),
        }
        for name, (pose, depths) in cases.items():
            r, s = ref.detach().requires_grad_(), src.detach().requires_grad_()
            out = nassd_ext.plane_sweep_volume(r, s, K_ref, K_src, pose, depths, mode=mode,
                                               groups=groups)
            out.backward(torch.ones_like(out))
            for t in (out, r.grad, s.grad):
                assert torch.isfinite(t).all(), name
            if name != "extreme depths":
                warped = out[:, C:] if mode == "concat" else out
                assert (warped == 0).all(), name
                assert (s.grad == 0).all(), name

    @pytest.mark.parametrize("mode,groups", MODES[:3], ids=MODE_IDS[:3])
    def test_empty(self, device, mode, groups):
        for B, D in ((0, 4), (2, 0)):
            ref, src, K_ref, K_src, T, depths = make_case(8, B=2, device=device)
            ref, src, K_ref, K_src, T = (t[:B].detach().requires_grad_(t is ref or t is src)
                                         for t in (ref, src, K_ref, K_src, T))
            depths = depths[:B, :D]
            out = nassd_ext.plane_sweep_volume(ref, src, K_ref, K_src, T, depths, mode=mode,
                                               groups=groups)
            channels = {"concat": 16, "warp": 8, "correlation": groups}[mode]
            assert out.shape == (B, channels, D, 7, 13)
            out.sum().backward()
            assert ref.grad.shape == ref.shape and src.grad.shape == src.shape
            assert (ref.grad == 0).all() and (src.grad == 0).all()

    @pytest.mark.parametrize("size", [(1, 1), (1, 6), (5, 1), (2, 2)], ids=str)
    def test_tiny_source_image(self, device, size):
        inputs = make_case(9, Hs=size[0], Ws=size[1], device=device, dtype=torch.float64)
        ref, src = (t.detach().requires_grad_() for t in inputs[:2])
        out = nassd_ext.plane_sweep_volume(ref, src, *inputs[2:], mode="concat")
        ref2, src2 = (t.detach().requires_grad_() for t in inputs[:2])
        expected = reference.plane_sweep_volume(ref2, src2, *inputs[2:], mode="concat")
        torch.testing.assert_close(out, expected, **TOL[torch.float64])
        upstream = torch.randn_like(out)
        grads = torch.autograd.grad(out, (ref, src), upstream)
        exp = torch.autograd.grad(expected, (ref2, src2), upstream)
        for got, want in zip(grads, exp):
            torch.testing.assert_close(got, want, **TOL[torch.float64])


def _translated(T, tx, ty, tz):
    T = T.clone()
    T[:, 0, 3] += tx
    T[:, 1, 3] += ty
    T[:, 2, 3] += tz
    return T


# --- argument errors ------------------------------------------------------------------------------
def _good():
    return make_case(10, C=4, H=4, W=5, Hs=5, Ws=6, D=3)


def _replace(index, value):
    inputs = _good()
    inputs[index] = value(inputs[index]) if callable(value) else value
    return inputs


BAD_INPUTS = {
    "ref rank": (lambda: _replace(0, lambda t: t[0]), ValueError, "ref must be"),
    "src channels": (lambda: _replace(1, lambda t: t[:, :3]), ValueError, "src must be"),
    "src rank": (lambda: _replace(1, lambda t: t[0]), ValueError, "src must be"),
    "batch of src": (lambda: _replace(1, lambda t: t[:1]), ValueError, "src must be"),
    "K_ref shape": (lambda: _replace(2, lambda t: t[:, :2]), ValueError, "K_ref must be"),
    "K_src batch": (lambda: _replace(3, lambda t: t[:1]), ValueError, "K_src must have batch"),
    "K_ref singular": (lambda: _replace(2, lambda t: t * torch.tensor([0.0, 1, 1]).view(3, 1)),
                       ValueError, "K_ref is not invertible"),
    "pose shape": (lambda: _replace(4, lambda t: t[:, :2]), ValueError, "src_T_ref must be"),
    "pose batch": (lambda: _replace(4, lambda t: t[:1]), ValueError, "src_T_ref must have batch"),
    "NaN pose": (lambda: _replace(4, lambda t: t.index_fill(2, torch.tensor([3]), math.nan)),
                 ValueError, "src_T_ref has non-finite"),
    "inf pose": (lambda: _replace(4, lambda t: t.index_fill(1, torch.tensor([0]), math.inf)),
                 ValueError, "src_T_ref has non-finite"),
    "all-zero pose": (lambda: _replace(4, torch.zeros_like), ValueError,
                      r"src_T_ref\[0\] is not a rigid motion"),
    "scaled rotation": (lambda: _replace(4, lambda t: t * torch.tensor([1000.0, 1000, 1000, 1])),
                        ValueError,
                        r"src_T_ref\[0\] is not a rigid motion"),
    "reflection": (lambda: _replace(4, lambda t: t * torch.tensor([-1.0, 1, 1, 1]).view(4, 1)),
                   ValueError, r"det R = -1"),
    "depths rank": (lambda: _replace(5, lambda t: t[..., None]), ValueError, "depths must be"),
    "depths batch": (lambda: _replace(5, lambda t: t[:1]), ValueError, "depths must have batch"),
    "per-pixel depths size": (lambda: _replace(5, lambda t: torch.ones(2, 3, 4, 4)), ValueError,
                              "per-pixel depths"),
    "src dtype": (lambda: _replace(1, lambda t: t.double()), TypeError, "src has dtype"),
    "integer ref": (lambda: _replace(0, lambda t: t.long()), TypeError, "ref must be float"),
    "integer depths": (lambda: _replace(5, lambda t: t.long()), TypeError, "depths must be float"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_raises(case):
    make_inputs, error, match = BAD_INPUTS[case]
    with pytest.raises(error, match=match):
        nassd_ext.plane_sweep_volume(*make_inputs())


def test_bad_mode_and_groups_raise():
    inputs = _good()
    with pytest.raises(ValueError, match="mode must be one of"):
        nassd_ext.plane_sweep_volume(*inputs, mode="cost")
    with pytest.raises(ValueError, match="groups must be a positive divisor"):
        nassd_ext.plane_sweep_volume(*inputs, mode="correlation", groups=3)
    with pytest.raises(ValueError, match="groups must be a positive divisor"):
        nassd_ext.plane_sweep_volume(*inputs, mode="correlation", groups=0)


def test_kernel_guards_raise():
    # Direct dispatcher calls skip the Python checks; the kernels' own guards still apply.
    inputs = _good()
    with pytest.raises(RuntimeError, match="mode must be 'concat', 'warp' or 'correlation'"):
        torch.ops.nassd.plane_sweep_volume(*inputs, "cost", 1)
    with pytest.raises(RuntimeError, match="groups"):
        torch.ops.nassd.plane_sweep_volume(*inputs, "correlation", 3)
    with pytest.raises(RuntimeError, match="src must have the batch and channels"):
        torch.ops.nassd.plane_sweep_volume(inputs[0], inputs[1][:, :3], *inputs[2:], "concat", 1)
    with pytest.raises(RuntimeError, match="grad must have the shape of the output"):
        torch.ops.nassd._plane_sweep_volume_backward(torch.ones(2, 8, 3, 4, 4), *inputs, "warp", 1)


@pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device")
def test_mismatched_devices_raise():
    inputs = _good()
    for index, name in enumerate(("src", "K_ref", "K_src", "src_T_ref", "depths"), start=1):
        moved = list(inputs)
        moved[index] = moved[index].cuda()
        with pytest.raises(ValueError, match=f"{name} is on cuda"):
            nassd_ext.plane_sweep_volume(*moved)


# --- geometry on real data ------------------------------------------------------------------------
SCENES = [p.name for p in demon_scenes()]


def _load_scene(scene: Path):
    images = [np.asarray(Image.open(scene / f"{i:04d}.jpg").convert("RGB"), dtype=np.float32) / 255
              for i in (0, 1)]
    depth = np.load(scene / "0000.npy").astype(np.float32)
    K = np.loadtxt(scene / "cam.txt").reshape(3, 3)
    poses = np.loadtxt(scene / "poses.txt").reshape(-1, 3, 4)
    P = [np.vstack([p, [0, 0, 0, 1]]) for p in poses[:2]]
    src_T_ref = P[1] @ np.linalg.inv(P[0])  # DESIGN §2: src_T_ref = P_src P_ref^-1
    to = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    return (to(images[0]).permute(2, 0, 1), to(images[1]).permute(2, 0, 1), to(depth),
            to(K).float(), to(src_T_ref).float())


@pytest.mark.parametrize("scene", SCENES)
def test_warp_on_real_frames(device, scene):
    image0, image1, depth, K, src_T_ref = _load_scene(DEMON_SAMPLES / scene)
    H, W = depth.shape
    valid_depth = torch.isfinite(depth) & (depth > 0)
    gt = torch.where(valid_depth, depth, torch.full_like(depth, math.inf))
    args = dict(K_ref=K[None].to(device), K_src=K[None].to(device), src_T_ref=src_T_ref[None].to(device),
                depths=gt.view(1, 1, H, W).to(device), mode="warp")
    warped = nassd_ext.plane_sweep_volume(image0[None].to(device), image1[None].to(device),
                                          **args)[0, :, 0].cpu()
    # Pixels whose four bilinear taps all land inside the source image: warping ones gives 1.
    ones = torch.ones(1, 3, H, W, device=device)
    inside = nassd_ext.plane_sweep_volume(ones, ones, **args)[0, 0, 0].cpu() > 1 - 1e-4
    mask = valid_depth & inside
    assert mask.float().mean() > 0.3, "too few pixels land inside the source image"
    warped_error = mean_abs_error(warped, image0, mask)
    unwarped_error = mean_abs_error(image1, image0, mask)
    # (MVS frames: 0.035 vs 0.053; SUN3D: 0.031 vs 0.12.)
    assert warped_error < 0.7 * unwarped_error, (warped_error, unwarped_error)
    # The ground-truth depth is where the photometric error is lowest: 20% off is worse.
    for scale in (0.8, 1.25):
        off = nassd_ext.plane_sweep_volume(image0[None].to(device), image1[None].to(device),
                                           **{**args, "depths": args["depths"] * scale})[0, :, 0]
        assert warped_error < mean_abs_error(off.cpu(), image0, mask), scale
    # The same warp as an independent inverse warp of the test helpers.
    expected, helper_mask = warp_to_reference(image1, depth[None], K, src_T_ref)
    both = mask & helper_mask
    assert (warped - expected).abs().mean(0)[both].max() < 1e-3


@pytest.mark.parametrize("mode", ["concat", "correlation"])
def test_autocast_bf16(device, mode):
    """Under autocast the features run in bfloat16 while the projection stays in float32."""
    ref, src, K_ref, K_src, T, depths = make_case(5, device=device)
    with torch.autocast(device.type, dtype=torch.bfloat16):
        got = nassd_ext.plane_sweep_volume(ref, src, K_ref, K_src, T, depths, mode, 2)
    want = reference.plane_sweep_volume(ref.bfloat16(), src.bfloat16(), K_ref, K_src, T, depths,
                                        mode, 2)
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got, want, **TOL[torch.bfloat16])


@pytest.mark.parametrize("mode, groups, per_pixel", list(_cases()))
def test_fresh_seed_matches_reference(device, fresh_seed, mode, groups, per_pixel):
    """Forward and backward against the reference on geometry drawn from a new seed each run."""
    ref, src, *geometry = make_case(fresh_seed, per_pixel=per_pixel, device=device,
                                    dtype=torch.float64, H=9, W=15, Hs=8, Ws=17)
    outs, grads = [], []
    for op in (nassd_ext.plane_sweep_volume, reference.plane_sweep_volume):
        r, s = ref.detach().requires_grad_(), src.detach().requires_grad_()
        out = op(r, s, *geometry, mode=mode, groups=groups)
        upstream = torch.linspace(-1, 1, out.numel(), dtype=out.dtype, device=out.device)
        outs.append(out)
        grads.append(torch.autograd.grad((out * upstream.view_as(out)).sum(), (r, s),
                                         allow_unused=True))
    torch.testing.assert_close(outs[0], outs[1], **TOL[torch.float64])
    for got, want, like in zip(grads[0], grads[1], (ref, src)):
        want = torch.zeros_like(like) if want is None else want  # warp mode: no grad to ref
        torch.testing.assert_close(got, want, **TOL[torch.float64])


@pytest.mark.parametrize("scale", [0.3, 1.0, 3.0], ids=["src_small", "src_same", "src_large"])
@pytest.mark.parametrize("mode,groups", MODES[:4], ids=MODE_IDS[:4])
def test_backward_strong_rotation_and_resolution(device, fresh_seed, mode, groups, scale):
    """The gradient to src against the reference where source and reference resolutions differ
    (one source pixel receives from many reference pixels, or from a fraction of one) and under
    rotations of up to ~0.7 rad, where the planes' horizons cross the source image."""
    H, W = 11, 14
    Hs, Ws = max(2, round(H * scale)), max(2, round(W * scale))
    ref, src, K_ref, K_src, T, depths = make_case(fresh_seed, B=3, H=H, W=W, Hs=Hs, Ws=Ws,
                                                  device=device, dtype=torch.float64)
    g = torch.Generator().manual_seed(fresh_seed)
    T = T.clone()
    T[:, :3, :3] = _rotation(1.4 * (torch.rand(3, 3, generator=g, dtype=torch.float64) - 0.5)).to(device)
    grads = []
    for op in (nassd_ext.plane_sweep_volume, reference.plane_sweep_volume):
        r, s = ref.detach().requires_grad_(), src.detach().requires_grad_()
        out = op(r, s, K_ref, K_src, T, depths, mode=mode, groups=groups)
        upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(fresh_seed),
                               dtype=out.dtype).to(device)
        grads.append(torch.autograd.grad(out, s, upstream)[0])
    torch.testing.assert_close(grads[0], grads[1], **TOL[torch.float64])


@pytest.mark.parametrize("mode,groups", [("concat", 1), ("warp", 1), ("correlation", 4)],
                         ids=["concat", "warp", "corr4"])
def test_backward_is_bitwise_repeatable(device, mode, groups):
    """With plane depths (B,D) the backward adds its terms in a fixed order on every device: two
    backward passes give bitwise equal gradients (also under torch.use_deterministic_algorithms)."""
    inputs = make_case(11, B=2, C=16, H=30, W=41, Hs=29, Ws=43, D=9, device=device)
    before = torch.are_deterministic_algorithms_enabled()
    try:
        torch.use_deterministic_algorithms(True)
        grads = []
        for _ in range(2):
            ref, src = (t.detach().requires_grad_() for t in inputs[:2])
            out = nassd_ext.plane_sweep_volume(ref, src, *inputs[2:], mode=mode, groups=groups)
            upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(3)).to(device)
            grads.append(torch.autograd.grad(out, (ref, src), upstream))
    finally:
        torch.use_deterministic_algorithms(before)
    for first, second in zip(*grads):
        assert torch.equal(first, second)


def test_per_pixel_backward_follows_deterministic_setting(device):
    """Per-pixel depths: the CPU backward is deterministic (bitwise repeatable); the CUDA one adds
    with atomics, so torch.use_deterministic_algorithms(True) makes it raise."""
    inputs = make_case(12, per_pixel=True, device=device)
    before = torch.are_deterministic_algorithms_enabled()
    try:
        torch.use_deterministic_algorithms(True)
        grads = []
        for _ in range(2):
            ref, src = (t.detach().requires_grad_() for t in inputs[:2])
            out = nassd_ext.plane_sweep_volume(ref, src, *inputs[2:], mode="concat")
            if device.type == "cuda":
                with pytest.raises(RuntimeError, match="per-pixel depths"):
                    out.sum().backward()
                return
            grads.append(torch.autograd.grad(out.sum(), (ref, src)))
    finally:
        torch.use_deterministic_algorithms(before)
    for first, second in zip(*grads):
        assert torch.equal(first, second)

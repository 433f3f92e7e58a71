"""The two CUDA scatters of plane_sweep_volume's gradient to src (NASSD_PLANE_SWEEP_SCATTER):
`atomic` (four global atomics per sample) and `tiled` (a block's samples summed in shared memory,
one global atomic per touched source pixel), both against the reference.

The source-to-reference scale sets which path of the tiled kernel runs: at 0.3 a 32x8 tile of
reference pixels lands in a few source cells (shared memory); at 8 it spans more cells than the
shared buffer holds, and the block adds its terms to global memory directly.
"""
import pytest
import torch

import nassd_ext
from nassd_ext import reference

from conftest import TOL, cuda, noncontiguous
from test_plane_sweep_volume import MODES, MODE_IDS, _rotation, make_case

pytestmark = [cuda, pytest.mark.cuda]
SCATTERS = ("atomic", "tiled")


def src_gradient(op, inputs, mode, groups, upstream):
    ref, src = (t.detach().requires_grad_() for t in inputs[:2])
    out = op(ref, src, *inputs[2:], mode=mode, groups=groups)
    return torch.autograd.grad(out, src, upstream.to(out.dtype))[0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16], ids=str)
@pytest.mark.parametrize("scale", [0.3, 1.0, 8.0], ids=["src_small", "src_same", "src_large"])
@pytest.mark.parametrize("per_pixel", [False, True], ids=["planes", "per_pixel"])
@pytest.mark.parametrize("mode,groups", MODES, ids=MODE_IDS)
def test_scatters_match_reference(monkeypatch, fresh_seed, mode, groups, per_pixel, scale, dtype):
    # Odd sizes: tiles cut at the image's right and bottom edges; 21 planes: a partial group.
    H, W, D = 19, 45, 21
    Hs, Ws = max(2, round(H * scale)), max(2, round(W * scale))
    inputs = make_case(fresh_seed, B=2, C=8, H=H, W=W, Hs=Hs, Ws=Ws, D=D, per_pixel=per_pixel,
                       device="cuda", dtype=dtype)
    g = torch.Generator().manual_seed(fresh_seed)
    inputs[4] = inputs[4].clone()
    inputs[4][:, :3, :3] = _rotation(
        0.6 * (torch.rand(2, 3, generator=g, dtype=torch.float64) - 0.5)).to(inputs[4])
    inputs[1] = noncontiguous(inputs[1])
    channels = {"concat": 16, "warp": 8, "correlation": groups}[mode]
    upstream = torch.randn(2, channels, D, H, W, generator=g, dtype=torch.float64).cuda()

    low = dtype == torch.bfloat16
    want_inputs = [t.float() if low and i < 2 else t for i, t in enumerate(inputs)]
    want = src_gradient(reference.plane_sweep_volume, want_inputs, mode, groups, upstream)
    if dtype == torch.float32:
        # With sources 8x the reference and rotations to 0.3 rad, float32 projection puts samples
        # 1e-3 px off (in the reference as in the kernels), which moves their bilinear weights by
        # as much: no fixed tolerance separates that from a bug. Both are held to the float64
        # gradient of the same inputs instead, the kernels to 3x the reference's own error.
        exact = src_gradient(reference.plane_sweep_volume, [t.double() for t in inputs], mode,
                             groups, upstream)
        ref_error = float((want.double() - exact).abs().max())
        bound = 3 * ref_error + TOL[dtype]["atol"]
    got = {}
    for scatter in SCATTERS:
        monkeypatch.setenv("NASSD_PLANE_SWEEP_SCATTER", scatter)
        got[scatter] = src_gradient(nassd_ext.plane_sweep_volume, inputs, mode, groups, upstream)
        assert got[scatter].dtype == dtype
        if dtype == torch.float32:
            error = float((got[scatter].double() - exact).abs().max())
            assert error <= bound, (f"{scatter} scatter: {error:.3g} from the float64 gradient, "
                                    f"the float32 reference {ref_error:.3g}")
        else:
            torch.testing.assert_close(got[scatter].to(want.dtype), want, **TOL[dtype],
                                       msg=lambda m: f"{scatter} scatter: {m}")
    # The same terms in another order: as close to each other as float rounding allows.
    torch.testing.assert_close(got["tiled"], got["atomic"], **TOL[dtype])


def test_unknown_scatter_is_refused(monkeypatch):
    inputs = make_case(0, device="cuda")
    upstream = torch.ones(2, 16, 7, 7, 13, dtype=torch.float64, device="cuda")
    monkeypatch.setenv("NASSD_PLANE_SWEEP_SCATTER", "gather")
    with pytest.raises(RuntimeError, match="NASSD_PLANE_SWEEP_SCATTER must be 'atomic' or 'tiled'"):
        src_gradient(nassd_ext.plane_sweep_volume, inputs, "concat", 1, upstream)

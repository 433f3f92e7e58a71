import math

import pytest
import torch

from data_helpers import mean_abs_error, warp_to_reference
from nassd.data.augment import Compose, PhotometricJitter, RandomScaleCrop, scale_and_crop
from nassd.data.demon import DemonDataset
from nassd.data.sample import make_sample
from nassd.data.synthetic.dataset import write_synthetic_dataset

H, W = 60, 80


def smooth_sample():
    """Images smooth in (u, v) (bilinear resampling is near exact), a slanted-plane depth."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32),
                          indexing="ij")
    image = torch.stack([0.5 + 0.4 * torch.sin(u / 9), 0.5 + 0.4 * torch.cos(v / 7),
                         (u + v) / (H + W)])
    depth = (2.0 + u / W + 0.5 * v / H)[None]
    normal = torch.nn.functional.normalize(torch.stack([u - W / 2, v - H / 2, -torch.full_like(u, 50)]), dim=0)
    K = torch.tensor([[70.0, 0.0, 41.0], [0.0, 72.0, 28.0], [0.0, 0.0, 1.0]])
    labels = (u.long() % 4).to(torch.uint8)[None]
    return make_sample(image, torch.stack([image.flip(-1), image * 0.5]), K,
                       torch.eye(4).expand(2, 4, 4), depth, normal=normal, labels=labels)


@pytest.mark.parametrize("scale,top,left", [(1.0, 5, 7), (1.37, 11, 20), (0.9, 0, 3)])
def test_crop_keeps_projection_and_content_together(scale, top, left):
    sample = smooth_sample()
    out = scale_and_crop(sample, scale, top, left, (40, 50))
    assert out["ref_image"].shape == (3, 40, 50) and out["src_images"].shape == (2, 3, 40, 50)
    for key in ("depth", "normal", "labels"):
        assert out[key].shape[-2:] == (40, 50) and out[key].dtype == sample[key].dtype
    torch.testing.assert_close(out["src_T_ref"], sample["src_T_ref"])
    K, K2 = sample["K"].double(), out["K"].double()
    for u2, v2 in ((10, 12), (25, 20), (41, 33)):
        # the 3D point seen at crop pixel (u2, v2) projects with the old K to (u, v) ...
        X = torch.linalg.solve(K2, torch.tensor([u2, v2, 1.0], dtype=torch.float64)) * 3.0
        p = K @ X
        u, v = float(p[0] / p[2]), float(p[1] / p[2])
        # ... where the original image shows the same content (bilinear lookup; a downscale
        # is antialiased, which blurs these smooth images by up to ~3e-3)
        grid = torch.tensor([[[[u / (W - 1) * 2 - 1, v / (H - 1) * 2 - 1]]]])
        old = torch.nn.functional.grid_sample(sample["ref_image"][None], grid, align_corners=True)
        torch.testing.assert_close(out["ref_image"][:, v2, u2], old.flatten(), atol=4e-3, rtol=0)
        # nearest-neighbour maps carry the exact ground truth of the nearest original pixel
        for key in ("depth", "normal", "labels"):
            torch.testing.assert_close(out[key][:, v2, u2], sample[key][:, round(v), round(u)])


def test_crop_rejects_what_does_not_fit():
    with pytest.raises(ValueError, match="does not fit"):
        scale_and_crop(smooth_sample(), 1.0, 30, 0, (40, 50))


def test_random_scale_crop_is_seeded_and_fits():
    sample = smooth_sample()
    make = lambda: RandomScaleCrop((56, 72), (0.5, 1.3), generator=torch.Generator().manual_seed(4))
    a, b = make()(sample), make()(sample)
    torch.testing.assert_close(a["K"], b["K"])
    torch.testing.assert_close(a["ref_image"], b["ref_image"])
    for _ in range(20):
        out = RandomScaleCrop((56, 72), (0.5, 1.3))(sample)
        assert out["ref_image"].shape == (3, 56, 72)
        assert out["K"][0, 0] >= sample["K"][0, 0] * 0.9     # scale raised to fit the crop


def test_scaled_crop_of_rendered_views_still_lines_up(tmp_path):
    write_synthetic_dataset(tmp_path, num_scenes=1, views_per_scene=2, height=96, width=128, seed=1)
    sample = DemonDataset(tmp_path, "train")[0]
    out = scale_and_crop(sample, 1.5, 20, 30, (96, 128))
    warped, valid = warp_to_reference(out["src_images"][0], out["depth"], out["K"], out["src_T_ref"][0])
    assert mean_abs_error(warped, out["ref_image"], valid) < 0.02
    # the same crop read with the un-updated K does not line up
    stale, valid_stale = warp_to_reference(out["src_images"][0], out["depth"], sample["K"],
                                           out["src_T_ref"][0])
    assert mean_abs_error(stale, out["ref_image"], valid_stale) > 2 * mean_abs_error(
        warped, out["ref_image"], valid)


def test_photometric_jitter_shared_or_per_view():
    sample = smooth_sample()
    out = PhotometricJitter(0.2, 0.3, generator=torch.Generator().manual_seed(0))(sample)
    images = torch.cat([sample["ref_image"][None], sample["src_images"]])
    jittered = torch.cat([out["ref_image"][None], out["src_images"]])
    inside = (jittered > 0) & (jittered < 1)
    # one affine map x -> a x + c for all views: fit it on view 0, check the others
    x, y = images[0][inside[0]], jittered[0][inside[0]]
    a = ((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum()
    c = y.mean() - a * x.mean()
    assert not math.isclose(float(a), 1.0, abs_tol=1e-3)
    torch.testing.assert_close(jittered[inside], (a * images + c)[inside], atol=1e-5, rtol=0)
    per_view = PhotometricJitter(0.2, 0.3, per_view=True, generator=torch.Generator().manual_seed(0))
    out = per_view(sample)
    ratio = lambda img, src: ((img - img.mean()).std() / (src - src.mean()).std())
    contrasts = [float(ratio(o, i)) for o, i in zip([out["ref_image"], *out["src_images"]], images)]
    assert max(contrasts) - min(contrasts) > 1e-3
    composed = Compose(RandomScaleCrop((40, 50)), PhotometricJitter())(sample)
    assert composed["ref_image"].shape == (3, 40, 50) and "normal" in composed

"""Resizing, cropping and padding keep images, per-pixel ground truth and K on one pixel grid.

A coordinate ramp (every pixel's value is its own column, or row) is resampled, and each output
pixel must show the input coordinate that its K says it sees: ``u = fx (u' - cx') / fx' + cx``.
Away from the border a linear filter reproduces a ramp, so a shift between the picture and K
shows as a mean error in pixels. (Torch's antialiasing filter samples its triangle kernel at the
input taps; at non-integer scales that jitters a ramp by up to ~0.08 px around the true value,
without shifting it.)
"""
import pytest
import torch

from nassd.data.augment import scale_and_crop
from nassd.data.resample import pad_sample, resize_sample
from nassd.data.sample import make_sample
from nassd.data.datasets import ResizedDataset


def ramp_sample(height, width):
    """Images whose channels are u / W, v / H and 0.5; depth = u + 1, normal = (u, v, -1)
    (unnormalised, to read coordinates back), labels = v (mod 256); an off-centre K."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                          torch.arange(width, dtype=torch.float32), indexing="ij")
    image = torch.stack([u / width, v / height, torch.full_like(u, 0.5)])
    K = torch.tensor([[0.9 * width, 0.0, 0.47 * width], [0.0, 0.9 * width, 0.53 * height],
                      [0.0, 0.0, 1.0]])
    return make_sample(image, image[None].repeat(2, 1, 1, 1), K, torch.eye(4).expand(2, 4, 4),
                       (u + 1)[None], normal=torch.stack([u, v, -torch.ones_like(u)]),
                       labels=(v.long() % 256).to(torch.uint8)[None])


def seen_coordinates(sample, out):
    """(u, v) of the input that each output pixel sees according to the two K: (2, H', W')."""
    height, width = out["ref_image"].shape[-2:]
    K, K2 = sample["K"].double(), out["K"].double()
    v2, u2 = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                            torch.arange(width, dtype=torch.float64), indexing="ij")
    u = K[0, 0] * (u2 - K2[0, 2]) / K2[0, 0] + K[0, 2]
    v = K[1, 1] * (v2 - K2[1, 2]) / K2[1, 1] + K[1, 2]
    return torch.stack([u, v])


def check_alignment(sample, out, margin):
    in_h, in_w = sample["ref_image"].shape[-2:]
    seen = seen_coordinates(sample, out)
    inner = (slice(margin, -margin), slice(margin, -margin))
    for image in (out["ref_image"], *out["src_images"]):
        shown = torch.stack([image[0].double() * in_w, image[1].double() * in_h])
        error = (shown - seen)[:, inner[0], inner[1]]
        shift = error.mean(dim=(1, 2)).abs().max()
        assert shift < 0.01, f"the image is shifted by {shift:.3f} input px against its K"
        assert error.abs().max() < 0.1, f"the image is {error.abs().max():.3f} input px off its K"
    # nearest-neighbour ground truth: the input pixel nearest to the seen point (to 0.5 px,
    # plus float32 rounding of K)
    near = 0.5 + 1e-3
    assert ((out["depth"][0].double() - 1 - seen[0]).abs() <= near).all()
    assert ((out["normal"][:2].double() - seen).abs() <= near).all()
    label_error = (out["labels"][0].double() - seen[1] + 128) % 256 - 128   # labels are v mod 256
    assert (label_error.abs() <= near).all()


@pytest.mark.parametrize("size,new_size", [
    ((480, 640), (64, 96)),        # the demo's size: a 6.7x downscale
    ((480, 640), (240, 320)),
    ((375, 1242), (372, 1240)),    # KITTI to multiples of 4
    ((37, 53), (64, 96)),          # odd sizes, upscaled
    ((61, 45), (33, 29)),
], ids=str)
def test_resize_keeps_image_ground_truth_and_K_aligned(size, new_size):
    sample = ramp_sample(*size)
    out = resize_sample(sample, new_size)
    assert out["ref_image"].shape == (3, *new_size) and out["src_images"].shape == (2, 3, *new_size)
    for key in ("depth", "normal", "labels"):
        assert out[key].shape[-2:] == new_size and out[key].dtype == sample[key].dtype
    # the filter reaches about one input pixel (one output pixel when downscaling) past the
    # centre; the border pixels see a truncated filter and are left out
    check_alignment(sample, out, margin=3)


@pytest.mark.parametrize("scale,top,left", [(1.0, 5, 7), (1.37, 11, 20), (0.6, 0, 3)])
def test_scale_and_crop_keeps_image_ground_truth_and_K_aligned(scale, top, left):
    sample = ramp_sample(61, 83)
    out = scale_and_crop(sample, scale, top, left, (32, 40))
    assert out["ref_image"].shape == (3, 32, 40)
    check_alignment(sample, out, margin=3)


def test_padding_keeps_K_and_adds_no_ground_truth():
    sample = ramp_sample(15, 42)
    out = pad_sample(sample, (16, 44))
    torch.testing.assert_close(out["K"], sample["K"])
    torch.testing.assert_close(out["ref_image"][:, :15, :42], sample["ref_image"])
    torch.testing.assert_close(out["ref_image"][:, 15:, :42], sample["ref_image"][:, 14:15])
    for key in ("depth", "normal", "labels"):
        torch.testing.assert_close(out[key][:, :15, :42], sample[key])
        assert (out[key][:, 15:] == 0).all() and (out[key][:, :, 42:] == 0).all()
    with pytest.raises(ValueError, match="smaller"):
        pad_sample(sample, (12, 44))


def test_evaluation_samples_keep_the_native_grid():
    sample = ramp_sample(15, 42)
    out = ResizedDataset([sample])[0]
    assert out["ref_image"].shape[-2:] == (16, 44)
    torch.testing.assert_close(out["depth"][:, :15, :42], sample["depth"])
    resized = ResizedDataset([sample], (8, 20))[0]
    assert resized["ref_image"].shape[-2:] == (8, 20)

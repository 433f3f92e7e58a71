import io

import numpy as np
import pytest
from PIL import Image

from nassd.data.synthetic.photometric import (Photometry, add_sensor_noise, auto_exposure, blur,
                                              blur_kernel, develop, encode_jpeg, linear_to_srgb,
                                              random_photometry, srgb_to_linear)


def _image(seed=0, low=40, high=200, shape=(48, 64, 3)):
    return np.random.default_rng(seed).integers(low, high, shape).astype(np.uint8)


def test_srgb_curves_invert_each_other():
    v = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(v)), v, atol=1e-12)
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.2140, abs=1e-4)


def test_exposure_scales_the_linear_mean_by_the_gain_until_clipping():
    image = _image(low=40, high=150)
    linear = srgb_to_linear(image / 255.0)
    rng = np.random.default_rng(0)
    out = srgb_to_linear(develop(image, Photometry(exposure=1.5), rng) / 255.0)
    assert out.mean() == pytest.approx(1.5 * linear.mean(), rel=0.01)
    # a gain that drives everything past 1 clips to white
    assert (develop(image, Photometry(exposure=100.0), rng) == 255).all()
    assert np.array_equal(develop(image, Photometry(), rng), image)


def test_auto_exposure_brings_the_mean_to_the_target_within_its_range():
    image = _image(low=10, high=120)
    gain = auto_exposure(image, 0.2)
    out = srgb_to_linear(develop(image, Photometry(exposure=gain), np.random.default_rng(0)) / 255)
    assert gain > 1 and out.mean() == pytest.approx(0.2, rel=0.01)
    assert auto_exposure(np.zeros((4, 4, 3), np.uint8), 0.2) == 8.0
    assert auto_exposure(np.full((4, 4, 3), 255, np.uint8), 0.2) == 0.25


def test_white_balance_scales_each_channel():
    image = _image(low=40, high=150)
    linear = srgb_to_linear(image / 255.0)
    out = srgb_to_linear(develop(image, Photometry(white_balance=(1.2, 1.0, 0.8)),
                                 np.random.default_rng(0)) / 255.0)
    ratio = out.reshape(-1, 3).mean(0) / linear.reshape(-1, 3).mean(0)
    np.testing.assert_allclose(ratio, [1.2, 1.0, 0.8], rtol=0.01)


@pytest.mark.parametrize("intensity", [0.05, 0.2, 0.6])
def test_noise_variance_is_shot_times_intensity_plus_read_squared(intensity):
    shot, read = 2e-3, 4e-3
    flat = np.full((200, 200, 3), intensity)
    noisy = add_sensor_noise(flat, shot, read, np.random.default_rng(1))
    assert noisy.mean() == pytest.approx(intensity, abs=3e-4)
    assert noisy.var() == pytest.approx(shot * intensity + read ** 2, rel=0.03)


def test_shot_noise_grows_with_intensity_read_noise_does_not():
    rng = np.random.default_rng(2)
    shot_only = [add_sensor_noise(np.full((100, 100, 3), i), 1e-3, 0.0, rng).var()
                 for i in (0.1, 0.4)]
    read_only = [add_sensor_noise(np.full((100, 100, 3), i), 0.0, 1e-2, rng).var()
                 for i in (0.1, 0.4)]
    assert shot_only[1] == pytest.approx(4 * shot_only[0], rel=0.05)
    assert read_only[1] == pytest.approx(read_only[0], rel=0.05)


def test_blur_keeps_the_mean_smooths_and_smears_along_the_motion():
    kernel = blur_kernel(0.0, 6.0, 0.0)
    assert kernel.sum() == pytest.approx(1.0)
    y, x = np.mgrid[:kernel.shape[0], :kernel.shape[1]] - kernel.shape[0] // 2
    # a horizontal motion spreads the kernel along x, not along y
    assert (kernel * x ** 2).sum() > 5 * (kernel * y ** 2).sum()
    checker = np.indices((48, 64)).sum(0)[..., None] % 2 * np.ones(3)
    smooth = blur(checker, blur_kernel(1.0, 0.0, 0.0))
    assert smooth.mean() == pytest.approx(checker.mean(), abs=0.01)
    assert smooth.var() < 0.1 * checker.var()


def test_jpeg_differs_from_the_lossless_image_and_decodes_close_to_it():
    yy, xx = np.mgrid[:48, :64]
    image = np.stack([xx * 4, yy * 5, (xx + yy) * 2], -1).astype(np.uint8)
    image = np.clip(image.astype(int) + _image(3, 0, 30), 0, 255).astype(np.uint8)
    sizes = {}
    for quality in (60, 95):
        data = encode_jpeg(image, quality)
        sizes[quality] = len(data)
        with Image.open(io.BytesIO(data)) as decoded:
            assert decoded.format == "JPEG"
            pixels = np.asarray(decoded.convert("RGB")).astype(float)
        assert pixels.shape == image.shape and not np.array_equal(pixels, image)
        assert np.abs(pixels - image).mean() < 8
    assert sizes[60] < sizes[95]


def test_random_photometry_is_deterministic_and_in_range():
    a = random_photometry(np.random.default_rng(5), 320)
    assert a == random_photometry(np.random.default_rng(5), 320)
    assert a != random_photometry(np.random.default_rng(6), 320)
    draws = [random_photometry(np.random.default_rng(s), 640) for s in range(50)]
    assert all(0.75 <= d.exposure <= 1.33 and d.white_balance[1] == 1.0 for d in draws)
    assert all(60 <= d.jpeg_quality <= 95 and d.motion <= 4.0 for d in draws)
    assert len({d.jpeg_quality for d in draws}) > 10


@pytest.mark.parametrize("kwargs, name", [({"exposure": 0.0}, "exposure"),
                                          ({"white_balance": (1.0, -1.0, 1.0)}, "white_balance"),
                                          ({"shot_noise": -1e-3}, "shot_noise"),
                                          ({"defocus": -1.0}, "defocus"),
                                          ({"jpeg_quality": 100}, "jpeg_quality")])
def test_bad_photometry_is_refused_by_name(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Photometry(**kwargs)

import numpy as np
import pytest

from nassd.data.synthetic.dataset import write_synthetic_dataset
from nassd.data.synthetic.textures import (PHOTOS, TEXTURE_DIR_ENV, copy_photos, photo_pyramid,
                                           sample_photo)


def test_pyramid_levels_average_two_by_two():
    levels = photo_pyramid("brick")
    assert levels[0].dtype == np.float32 and levels[0].ndim == 3 and levels[0].shape[2] == 3
    assert 0 <= levels[0].min() and levels[0].max() <= 1
    h, w = levels[1].shape[:2]
    np.testing.assert_allclose(levels[1], levels[0][:2 * h, :2 * w].reshape(h, 2, w, 2, 3)
                               .mean(axis=(1, 3)), atol=1e-6)
    assert min(levels[-1].shape[:2]) == 1


def test_sampling_hits_texels_and_mirrors_at_the_crop_edges(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    image = photo_pyramid("coffee")[0]
    crop = (37, 21, 101, 67)
    x = rng.integers(0, crop[2], 50).astype(np.float64)
    y = rng.integers(0, crop[3], 50).astype(np.float64)
    zero = np.zeros(50)
    exact = image[crop[1] + y.astype(int), crop[0] + x.astype(int)]
    np.testing.assert_allclose(sample_photo("coffee", crop, x, y, zero), exact, atol=1e-6)
    # mirrored repetition: texel -1 is texel 0, texel w is texel w-1, period 2w
    mirrored = sample_photo("coffee", crop, -1 - x, 2 * crop[3] + y, zero)
    np.testing.assert_allclose(mirrored, exact, atol=1e-6)
    # between two levels the colour is the linear blend of the two
    half = np.full(50, 1.5)
    blend = 0.5 * (sample_photo("coffee", crop, x, y, np.ones(50))
                   + sample_photo("coffee", crop, x, y, np.full(50, 2.0)))
    np.testing.assert_allclose(sample_photo("coffee", crop, x, y, half), blend, atol=1e-6)


def test_a_copied_photo_folder_renders_the_same_scenes(tmp_path, monkeypatch):
    write_synthetic_dataset(tmp_path / "a", 1, 2, 48, 64, seed=5, textures="photo")
    copied = copy_photos(tmp_path / "photos")
    assert sorted(p.stem for p in copied) == sorted(PHOTOS)
    monkeypatch.setenv(TEXTURE_DIR_ENV, str(tmp_path / "photos"))
    write_synthetic_dataset(tmp_path / "b", 1, 2, 48, 64, seed=5, textures="photo")
    for name in ("0000.png", "0001.png", "0000.npy", "poses.txt"):
        assert (tmp_path / "a" / "scene_00000" / name).read_bytes() == \
            (tmp_path / "b" / "scene_00000" / name).read_bytes()


def test_missing_photo_folder_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv(TEXTURE_DIR_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match=TEXTURE_DIR_ENV):
        photo_pyramid("brick")

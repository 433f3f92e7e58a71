import numpy as np
import pytest
import torch

from data_helpers import warp_to_reference
from nassd.cli import main as cli_main
from nassd.data.demon import DemonDataset
from nassd.data.synthetic.dataset import scene_frames, write_synthetic_dataset
from nassd.data.synthetic.furniture import random_furniture
from nassd.data.synthetic.lighting import irradiance
from nassd.data.synthetic.photo import random_photo_scene
from nassd.data.synthetic.photometric import Photometry
from nassd.data.synthetic.realism import PARALLAX, Realism, random_lights

H, W = 48, 64
EXACT = ("depth", "normal", "labels", "P")


def _frames(index, realism=None, seed=3, views=2, height=H, width=W):
    return scene_frames(seed, index, views, height, width, "photo", realism)


def test_all_off_is_the_photo_style_unchanged():
    K, frames = _frames(0)
    K_off, off = _frames(0, Realism())
    assert np.array_equal(K, K_off)
    for a, b in zip(frames, off):
        assert all(np.array_equal(a[k], b[k]) for k in ("image", *EXACT))


@pytest.mark.parametrize("parts", ["lights", "photometric", "lights,photometric"])
def test_lights_and_photometric_change_the_image_alone(parts):
    K, frames = _frames(1)
    K_real, real = _frames(1, Realism.parse(parts))
    assert np.array_equal(K, K_real)
    for a, b in zip(frames, real):
        assert all(np.array_equal(a[k], b[k]) for k in EXACT)
        assert not np.array_equal(a["image"], b["image"])
        assert ("photometry" in b) == ("photometric" in parts)


def test_realism_is_deterministic_per_seed_and_scene():
    realism = Realism.parse("all")
    K, a = _frames(2, realism)
    K_again, b = _frames(2, realism)
    assert np.array_equal(K, K_again)
    for x, y in zip(a, b):
        assert all(np.array_equal(x[k], y[k]) for k in ("image", *EXACT))
        assert x["photometry"] == y["photometry"]
    _, other = _frames(2, realism, seed=4)
    assert not np.array_equal(a[0]["image"], other[0]["image"])
    # the views of one scene draw their own camera effects
    assert a[0]["photometry"] != a[1]["photometry"]


def test_area_light_shading_is_the_same_in_every_view():
    # lit views of one scene agree under the exact warp, as the directional light's do
    K, frames = _frames(5, Realism(lights=True), views=3, height=96, width=128)
    Kt = torch.from_numpy(K)
    ref = frames[0]
    depth = torch.from_numpy(ref["depth"])[None]
    ref_image = torch.from_numpy(ref["image"]).permute(2, 0, 1).double() / 255
    for src in frames[1:]:
        T = torch.from_numpy(src["P"] @ np.linalg.inv(ref["P"]))
        image = torch.from_numpy(src["image"]).permute(2, 0, 1).double() / 255
        warped, valid = warp_to_reference(image, depth, Kt, T)
        seen, _ = warp_to_reference(torch.from_numpy(src["depth"])[None], depth, Kt, T)
        v, u = torch.meshgrid(torch.arange(96.0), torch.arange(128.0), indexing="ij")
        pixels = torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1).double()
        rays = torch.linalg.inv(Kt) @ pixels
        z = (T[:3, :3] @ (rays * depth.double().reshape(1, -1)) + T[:3, 3:])[2].reshape(96, 128)
        visible = valid & ((seen[0] - z).abs() < 0.01 * z)
        assert visible.float().mean() > 0.3
        error = (warped - ref_image).abs().amax(0)[visible]
        assert error.median() < 0.01 and (error < 0.05).float().mean() > 0.85


def test_lights_darken_surfaces_away_from_them():
    # the floor's brightness falls off with the distance from the lights' footprint
    scene = random_photo_scene(np.random.default_rng(7), "room")
    scene.lights, scene.ambient = random_lights(scene, np.random.default_rng(1))
    light = scene.lights[0]
    up = np.array([[0.0, 0.0, 1.0]])
    below = irradiance(scene.lights, scene.ambient, [], np.array([[*light.center[:2], 0.0]]), up)
    far_xy = np.where(light.center[:2] < scene.room.size[:2] / 2, scene.room.size[:2] - 0.1, 0.1)
    far = irradiance(scene.lights, scene.ambient, [], np.array([[*far_xy, 0.0]]), up)
    assert scene.ambient <= 0.25 and far[0] < 0.8 * below[0]


def test_cameras_widen_the_intrinsics_and_set_the_step_by_the_parallax():
    focal, offsets, ratios = [], [], []
    for index in range(6):
        K, frames = _frames(index, Realism(cameras=True))
        focal.append(K[0, 0] / W)
        offsets.append(abs(K[0, 2] - (W - 1) / 2) / W)
        centers = [-f["P"][:3, :3].T @ f["P"][:3, 3] for f in frames]
        ratios.append(np.linalg.norm(centers[1] - centers[0]) / np.median(frames[0]["depth"]))
        assert 0.55 <= focal[-1] <= 1.3 and offsets[-1] <= 0.06
    # the default style keeps f in 0.75-1 widths and the centre within 2%
    assert min(focal) < 0.75 or max(focal) > 1.0 or max(offsets) > 0.02
    # the step is the drawn fraction of the median depth (of a 1/8-size depth map)
    assert all(0.8 * PARALLAX[0] <= r <= 1.25 * PARALLAX[1] for r in ratios), ratios


def test_dataset_with_photometric_writes_jpeg_frames_the_reader_takes(tmp_path):
    write_synthetic_dataset(tmp_path / "plain", 1, 2, H, W, seed=9, textures="photo")
    write_synthetic_dataset(tmp_path / "real", 1, 2, H, W, seed=9, textures="photo",
                            realism=Realism(photometric=True))
    plain, real = tmp_path / "plain" / "scene_00000", tmp_path / "real" / "scene_00000"
    assert sorted(p.name for p in real.glob("000?.*")) == [
        "0000.jpg", "0000.npy", "0001.jpg", "0001.npy"]
    for name in ("0000.npy", "0001.npy", "poses.txt", "cam.txt", "0000_labels.npy"):
        assert (plain / name).read_bytes() == (real / name).read_bytes()
    sample = DemonDataset([real])[0]
    assert sample["ref_image"].shape == (3, H, W)
    assert not torch.equal(sample["ref_image"], DemonDataset([plain])[0]["ref_image"])


def test_bad_realism_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(ValueError, match="realism"):
        Realism.parse("lights,fog")
    with pytest.raises(ValueError, match="realism.*photo"):
        write_synthetic_dataset(tmp_path, 1, 2, H, W, realism=Realism(lights=True))
    with pytest.raises(SystemExit):
        cli_main(["synth", str(tmp_path), "--scenes", "1", "--textures", "photo",
                  "--realism", "fog"])
    assert "--realism" in capsys.readouterr().err
    assert str(Realism.parse("all")) == "lights,photometric,cameras,furniture"
    assert not Realism.parse("none") and Realism.parse("cameras") == Realism(cameras=True)
    assert Photometry().jpeg_quality is None


@pytest.mark.parametrize("layout", ["room", "open"])
def test_furniture_rests_on_the_floor_inside_the_room_with_thin_parts(layout):
    thin, count = 0, 0
    for seed in range(6):
        scene = random_photo_scene(np.random.default_rng(seed), layout)
        boxes = random_furniture(scene, np.random.default_rng([seed, 4]))
        again = random_furniture(scene, np.random.default_rng([seed, 4]))
        assert all(np.array_equal(a.center, b.center) and np.array_equal(a.half, b.half)
                   for a, b in zip(boxes, again)) and len(boxes) == len(again)
        for box in boxes:
            corners = box.center + (np.array(list(np.ndindex(2, 2, 2))) * 2 - 1) * box.half \
                @ box.rotation.T
            assert corners[:, 2].min() > -1e-9 and (corners <= scene.room.size + 1e-9).all()
            assert (corners[:, :2] >= -1e-9).all() and box.planar
        # every piece stands on the floor: some box of it reaches z = 0
        assert any(abs((b.center - np.abs(b.rotation) @ b.half)[2]) < 1e-9 for b in boxes)
        thin += sum(min(b.half[:2]) < 0.08 for b in boxes)
        count += len(boxes)
    assert count > 6 and thin > 0


def test_furniture_adds_objects_and_keeps_the_cameras_intrinsics():
    changed = 0
    for index in range(3):
        K, frames = _frames(index)
        K_f, furnished = _frames(index, Realism(furniture=True))
        assert np.array_equal(K, K_f)
        changed += sum(int((a["depth"] != b["depth"]).sum()) for a, b in zip(frames, furnished))
        _, again = _frames(index, Realism(furniture=True))
        assert all(np.array_equal(a["image"], b["image"]) for a, b in zip(furnished, again))
    assert changed > 0

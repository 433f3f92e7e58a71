"""``nassd reconstruct`` end to end on small rendered sequences, with a tiny untrained model."""
import json

import numpy as np
import pytest
import torch

from cli_helpers import TINY_MODEL, run_cli
from model_helpers import single_thread
from colmap_helpers import write_colmap_model
from nassd.checkpoint import FORMAT, VERSION, save_atomic
from nassd.config import config_from_dict
from nassd.data.colmap import depth_range, read_colmap_model
from nassd.data.geometry import backproject
from nassd.data.io import write_rgb
from nassd.data.synthetic import random_intrinsics, random_scene, random_views
from nassd.models import NASModel
from nassd.ply import read_ply

HEIGHT, WIDTH, VIEWS = 36, 52, 4

_single_thread = pytest.fixture(scope="module", autouse=True)(single_thread)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained tiny model in a checkpoint, as nassd train writes them."""
    config = config_from_dict({"model": TINY_MODEL})
    torch.manual_seed(0)
    model = NASModel.build(**config.model.build_kwargs())
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    return save_atomic({"format": FORMAT, "version": VERSION, "step": 0,
                        "config": config.to_dict(), "model": model.state_dict()}, path)


@pytest.fixture(scope="module")
def posed_photos(tmp_path_factory):
    """A rendered sequence as photos, and a COLMAP model of its true poses and points."""
    root = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(5)
    scene = random_scene(rng)
    K = random_intrinsics(rng, HEIGHT, WIDTH)
    frames = random_views(scene, rng, K, VIEWS, HEIGHT, WIDTH)
    names = [f"photo_{i}.png" for i in range(VIEWS)]
    (root / "images").mkdir()
    points = []
    for name, frame in zip(names, frames):
        write_rgb(root / "images" / name, frame["image"])
        camera = backproject(torch.from_numpy(frame["depth"])[None, None].double(),
                             torch.from_numpy(K)[None])[0].reshape(3, -1)[:, ::37].T.numpy()
        P = frame["P"]
        points.append((camera - P[:3, 3]) @ P[:3, :3])
    poses = np.stack([f["P"] for f in frames])
    model = write_colmap_model(root / "sparse", K, (HEIGHT, WIDTH), poses,
                               np.concatenate(points), names, text=False)
    return root / "images", model


def test_photos_with_a_colmap_model_to_a_fused_cloud(posed_photos, checkpoint, tmp_path, capsys):
    images, model = posed_photos
    out = tmp_path / "out"
    assert run_cli("reconstruct", images, out, "--colmap", model, "--checkpoint", checkpoint,
                   "--ops", "reference", "--device", "cpu", "--num-sources", 2,
                   "--batch-size", 4, "--no-progress") == 0
    printed = capsys.readouterr().out
    assert f"{VIEWS} of {VIEWS} images registered" in printed and "fused.ply" in printed
    views = read_colmap_model(model, images)
    for i, name in enumerate(views.names):
        view_dir = out / "views" / name.removesuffix(".png")
        depth = np.load(view_dir / "depth.npy")
        assert depth.shape == (HEIGHT, WIDTH)
        # depths in the model's units: inside the sweep range set from the view's sparse points
        near = 0.9 * depth_range(views, i)[0]
        assert (depth >= 0.99 * near).all() and (depth <= near * TINY_MODEL["num_planes"]).all()
        assert np.load(view_dir / "normal.npy").shape == (3, HEIGHT, WIDTH)
        for picture in ("depth.png", "normal.png", "confidence.png"):
            assert (view_dir / picture).is_file()
    cloud = read_ply(out / "fused.ply")
    assert {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"} == set(cloud)
    assert (out / "preview.png").stat().st_size > 1000
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings["seconds"]) == {"sfm", "setup", "depth", "fusion"}


def test_user_errors_say_what_to_do(posed_photos, checkpoint, tmp_path, capsys):
    images, model = posed_photos
    assert run_cli("reconstruct", images, tmp_path / "a", "--colmap", model) == 1
    assert "needs --checkpoint" in capsys.readouterr().err
    lonely = tmp_path / "one"
    lonely.mkdir()
    write_rgb(lonely / "a.png", np.zeros((8, 8, 3), np.uint8))
    assert run_cli("reconstruct", lonely, tmp_path / "b", "--checkpoint", checkpoint) == 1
    assert "1 image(s); reconstruct needs at least 2" in capsys.readouterr().err
    partial = tmp_path / "partial"
    partial.mkdir()
    for path in sorted(images.iterdir())[:2]:
        (partial / path.name).write_bytes(path.read_bytes())
    assert run_cli("reconstruct", partial, tmp_path / "c", "--colmap", model,
                   "--checkpoint", checkpoint) == 1
    assert "2 of the model's 4 images are not in" in capsys.readouterr().err

"""``nassd reconstruct`` end to end on small rendered sequences, with a tiny untrained model:
with a COLMAP model of the true poses, and with SfM on photographed synthetic scenes, whose
poses must match the ground truth."""
import contextlib
import functools
import io
import json
import os
import tempfile

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image

from cli_helpers import TINY_MODEL, run_cli
from model_helpers import single_thread
from colmap_helpers import write_colmap_model
from nassd.training.checkpoint import save_checkpoint
from nassd.training.config import config_from_dict
from nassd.mvs import colmap, view_outputs
from nassd.pictures import figures
from nassd.mvs.colmap import depth_range, is_pinhole_model, read_colmap_model, scene_depth_range
from nassd.data.geometry import backproject
from nassd.data.io import write_rgb
from nassd.data.synthetic.cameras import random_intrinsics
from nassd.data.synthetic.dataset import random_scene, random_views
from nassd.data.synthetic.photo import render_sequence
from nassd.models import NASModel
from nassd.data.ply import read_ply

HEIGHT, WIDTH, VIEWS = 36, 52, 4

_single_thread = pytest.fixture(scope="module", autouse=True)(single_thread)


def record_depth_bars(monkeypatch) -> list:
    """The (label, low, high) of the colour bar of every depth picture reconstruct saves."""
    # write_outputs imports save_figure from figures when it draws (the CLI starts without it)
    bars, save = [], figures.save_figure

    def recording_save(fig, path, fmt="png"):
        if path.name == "depth":
            (bar,) = [ax.images[0].colorbar for ax in fig.axes if ax.get_title() == "depth"]
            bars.append((bar.ax.get_ylabel(), bar.norm.vmin, bar.norm.vmax))
        return save(fig, path, fmt)

    monkeypatch.setattr(figures, "save_figure", recording_save)
    return bars


@contextlib.contextmanager
def captured_output():
    """What is written to stdout and stderr, pycolmap's C++ log (file descriptor 2) included:
    a dict filled with ``out`` and ``err`` on exit."""
    printed = {}
    with tempfile.TemporaryFile("w+") as fd_err, io.StringIO() as out, io.StringIO() as err:
        saved = os.dup(2)
        os.dup2(fd_err.fileno(), 2)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                yield printed
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            fd_err.seek(0)
            printed.update(out=out.getvalue(), err=err.getvalue() + fd_err.read())


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained tiny model in a checkpoint, as nassd train writes them."""
    config = config_from_dict({"model": TINY_MODEL})
    torch.manual_seed(0)
    model = NASModel.build(**config.model.build_kwargs())
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    return save_checkpoint({"step": 0, "config": config.to_dict(), "model": model.state_dict()},
                           path)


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


def test_photos_with_a_colmap_model_to_a_fused_cloud(posed_photos, checkpoint, tmp_path, capsys,
                                                     monkeypatch):
    images, model = posed_photos
    out = tmp_path / "out"
    bars = record_depth_bars(monkeypatch)
    assert run_cli("reconstruct", images, out, "--colmap", model, "--metric",
                   "--checkpoint", checkpoint, "--ops", "reference", "--device", "cpu",
                   "--num-sources", 2, "--batch-size", 4, "--no-progress") == 0
    printed = capsys.readouterr().out
    assert f"{VIEWS} of {VIEWS} images registered" in printed and "fused.ply" in printed
    views = read_colmap_model(model, images)
    # the true poses are metric: every depth picture in metres, on the scene's one scale
    assert bars == [("depth (m), inverse-depth scale\ncolour map turbo_r",
                     *scene_depth_range(views))] * VIEWS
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
    assert timings["depth_unit"] == "m"


def test_user_errors_say_what_to_do(posed_photos, checkpoint, tmp_path, monkeypatch, capsys):
    images, model = posed_photos
    monkeypatch.setattr("nassd.training.shipped.SHIPPED_MODEL_PLACES", (tmp_path / "none.pt",))
    assert run_cli("reconstruct", images, tmp_path / "a", "--colmap", model) == 1
    assert "needs --checkpoint" in capsys.readouterr().err
    lonely = tmp_path / "one"
    lonely.mkdir()
    write_rgb(lonely / "a.png", np.zeros((8, 8, 3), np.uint8))
    assert run_cli("reconstruct", lonely, tmp_path / "b", "--checkpoint", checkpoint) == 1
    assert "1 readable image(s); reconstruct needs at least 2" in capsys.readouterr().err
    partial = tmp_path / "partial"
    partial.mkdir()
    for path in sorted(images.iterdir())[:2]:
        (partial / path.name).write_bytes(path.read_bytes())
    assert run_cli("reconstruct", partial, tmp_path / "c", "--colmap", model,
                   "--checkpoint", checkpoint) == 1
    assert "2 of the model's 4 images are not in" in capsys.readouterr().err
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        write_rgb(blank / f"{i}.png", np.full((48, 64, 3), 120, np.uint8))
    assert run_cli("reconstruct", blank, tmp_path / "d", "--checkpoint", checkpoint) == 1
    assert "SfM registered 0 of 3 images" in capsys.readouterr().err
    assert run_cli("reconstruct", images, tmp_path / "e", "--metric",
                   "--checkpoint", checkpoint) == 1
    assert "--metric declares the --colmap model's poses metric" in capsys.readouterr().err


@pytest.fixture(scope="module")
def sfm_run(checkpoint, tmp_path_factory):
    """``nassd reconstruct`` with SfM on 8 photographed views (a seed whose views register;
    SIFT needs the photographic textures), the even ones at 320x240, the odd ones resized to
    240x180 (two cameras), beside a text file named ``broken.jpg``: (sequence, output folder,
    exit status, what it printed, the colour bars of its depth pictures)."""
    root = tmp_path_factory.mktemp("sfm")
    sequence = render_sequence(1, views=8, height=240, width=320)
    (root / "images").mkdir()
    for i, image in enumerate(sequence["images"]):
        if i % 2:
            image = np.asarray(Image.fromarray(image).resize((240, 180), Image.LANCZOS))
        write_rgb(root / "images" / f"{i:03d}.png", image)
    (root / "images" / "broken.jpg").write_text("not a photo")
    with pytest.MonkeyPatch.context() as monkeypatch, captured_output() as printed:
        bars = record_depth_bars(monkeypatch)
        # one thread: COLMAP repeats a run only single-threaded (with the seed); on all cores
        # a run now and then registered the images of one size only
        monkeypatch.setattr(colmap, "run_sfm", functools.partial(colmap.run_sfm, threads=1))
        status = run_cli("reconstruct", root / "images", root / "out", "--checkpoint",
                         checkpoint, "--ops", "reference", "--device", "cpu", "--max-size", 160,
                         "--num-sources", 3, "--batch-size", 4, "--no-progress")
    return sequence, root, status, printed, bars


def similarity_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per camera, the rotation error (degrees) and centre distance after the similarity
    ``X_true = s R X + t`` that best aligns the estimated world-to-camera ``poses`` to ``truth``
    (R from the camera orientations, s and t from the centres, by least squares)."""
    R, R_true = poses[:, :3, :3], truth[:, :3, :3]
    u, _, vt = np.linalg.svd(np.einsum("nji,njk->ik", R, R_true))    # sum R_i^T R_true_i
    align = (u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt).T
    centers = -np.einsum("nji,nj->ni", R, poses[:, :3, 3])
    centers_true = -np.einsum("nji,nj->ni", R_true, truth[:, :3, 3])
    a, b = centers - centers.mean(0), centers_true - centers_true.mean(0)
    scale = np.sum((a @ align.T) * b) / np.sum(a * a)
    moved = scale * (centers - centers.mean(0)) @ align.T + centers_true.mean(0)
    cosine = (np.einsum("nji,njk,lk->nil", R_true, R, align).trace(axis1=1, axis2=2) - 1) / 2
    return (np.degrees(np.arccos(np.clip(cosine, -1, 1))),
            np.linalg.norm(moved - centers_true, axis=1))


def test_sfm_recovers_the_true_poses(sfm_run):
    sequence, root, status, _, _ = sfm_run
    assert status == 0
    model, images = root / "out" / "sparse" / "0", root / "images"
    # one camera per image size, the smaller one's focal length 3/4 of the larger's
    cameras = pycolmap.Reconstruction(model).cameras
    focal = {(c.width, c.height): c.params[0] for c in cameras.values()}
    assert sorted(focal) == [(240, 180), (320, 240)]
    assert focal[240, 180] / focal[320, 240] == pytest.approx(0.75, rel=0.01)
    if not is_pinhole_model(model):                   # SIMPLE_RADIAL, undistorted by the command
        model, images = root / "out/undistorted/sparse", root / "out/undistorted/images"
    views = read_colmap_model(model, images)
    assert views.names == [f"{i:03d}.png" for i in range(8)]
    rotation, center = similarity_errors(views.poses, sequence["poses"])
    scene_size = float(np.median(sequence["depths"]))
    assert rotation.max() < 1.0 and center.max() < 0.01 * scene_size


def test_sfm_names_unreadable_files_and_keeps_pycolmap_quiet(sfm_run):
    _, root, status, printed, _ = sfm_run
    assert status == 0
    assert "8 of 8 images registered" in printed["out"]
    warnings = [line for line in printed["err"].splitlines() if "broken.jpg" in line]
    assert warnings == [f"warning: {root / 'images' / 'broken.jpg'} is not a readable image "
                        "(not an image format PIL knows); left out"]
    assert printed["err"].strip() == warnings[0]        # none of pycolmap's log lines


def test_sfm_depth_pictures_in_sfm_units_on_one_scale(sfm_run):
    _, root, status, _, bars = sfm_run
    assert status == 0
    assert len(bars) == 8 and len(set(bars)) == 1
    label, low, high = bars[0]
    assert label.startswith("depth (SfM units)") and 0 < low < high
    assert json.loads((root / "out" / "timings.json").read_text())["depth_unit"] == "SfM units"


def test_photos_to_a_fused_cloud_with_sfm(sfm_run):
    _, root, status, _, _ = sfm_run
    assert status == 0
    out = root / "out"
    assert len(list((out / "views").glob("*/depth.npy"))) == 8
    height, width = np.load(out / "views" / "000" / "depth.npy").shape
    assert width == 160 and height % 4 == 0 and 100 <= height <= 120   # undistortion crops
    assert {"nx", "red"} <= set(read_ply(out / "fused.ply"))
    assert (out / "preview.png").is_file() and (out / "sparse" / "0").is_dir()


@pytest.mark.parametrize("rename", ["../escape.png", "...png"])
def test_image_names_that_leave_the_folders_are_refused(posed_photos, checkpoint, tmp_path,
                                                        capsys, rename):
    # "../escape.png" leaves the image folder (and views/); "...png" is a file of the image
    # folder, but its output folder would be views/.. = the output folder itself.
    import pycolmap

    images, model = posed_photos
    photos = tmp_path / "photos" / "images"
    photos.mkdir(parents=True)
    reconstruction = pycolmap.Reconstruction(model)
    for image in reconstruction.images.values():
        name = rename if image.name == "photo_0.png" else image.name
        (photos / name).write_bytes((images / image.name).read_bytes())
        image.name = name
    renamed = tmp_path / "renamed"
    renamed.mkdir()
    reconstruction.write_binary(renamed)
    out = tmp_path / "photos" / "out"
    assert run_cli("reconstruct", photos, out, "--colmap", renamed, "--checkpoint", checkpoint,
                   "--ops", "reference", "--device", "cpu", "--num-sources", 2,
                   "--no-progress") == 1
    err = capsys.readouterr().err
    assert f"entry '{rename if rename.startswith('../') else '..'}' leaves" in err
    written = sorted(p.relative_to(tmp_path) for p in (tmp_path / "photos").rglob("*")
                     if p.suffix in (".npy", ".ply", ".json") or p.name == "views")
    assert written == []


def test_colmap_workspace_of_the_maps_colmaps_fusion_and_a_mesh(posed_photos, checkpoint,
                                                                tmp_path, monkeypatch):
    from functools import partial

    from nassd.mvs.colmap_workspace import poisson_mesh
    from nassd.data.colmap_dense import read_depth_map, read_normal_map
    from nassd.data.ply import read_mesh_ply

    images, model = posed_photos
    out = tmp_path / "out"
    # the untrained model's few fused points hold a surface only untrimmed, at a coarse octree
    monkeypatch.setattr("nassd.mvs.colmap_route.poisson_mesh", partial(poisson_mesh, depth=6,
                                                                   trim=0))
    assert run_cli("reconstruct", images, out, "--colmap", model, "--checkpoint", checkpoint,
                   "--ops", "reference", "--device", "cpu", "--num-sources", 2,
                   "--batch-size", 4, "--no-progress", "--colmap-workspace", "--mesh") == 0
    dense = out / "dense"
    views = read_colmap_model(dense / "sparse", dense / "images")
    assert views.names == [f"photo_{i}.png" for i in range(VIEWS)]
    for name in views.names:
        view_dir = out / "views" / name.removesuffix(".png")
        maps = dense / "stereo"
        assert np.allclose(read_depth_map(maps / "depth_maps" / f"{name}.geometric.bin"),
                           np.load(view_dir / "depth.npy"))
        assert np.allclose(read_normal_map(maps / "normal_maps" / f"{name}.geometric.bin"),
                           np.load(view_dir / "normal.npy"), atol=1e-5)
    lines = (dense / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert len(lines) == 2 * VIEWS and all(len(line.split(", ")) == 2 for line in lines[1::2])
    timings = json.loads((out / "timings.json").read_text())
    assert "colmap_fusion" in timings["seconds"]
    assert timings["colmap_fused_points"] == len(read_ply(dense / "fused.ply")["x"])
    assert (dense / "preview.png").is_file()
    assert timings["mesh_faces"] == len(read_mesh_ply(out / "meshed-poisson.ply")[1]) > 0
    assert "mesh" in timings["seconds"] and (out / "mesh_preview.png").is_file()


def test_images_that_differ_only_by_suffix_get_their_own_view_folders():
    from pathlib import Path

    names = ["a.jpg", "a.png", "b.jpg", "sub/c.JPG", "sub/c.png", "d.v2.png"]
    folders = view_outputs.view_folder_names(names)
    assert folders == [Path("a_jpg"), Path("a_png"), Path("b"), Path("sub/c_JPG"),
                       Path("sub/c_png"), Path("d.v2")]
    assert len(set(folders)) == len(names)

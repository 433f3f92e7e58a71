"""COLMAP's dense array files and workspaces: the format against bytes written here by plain
numpy, round trips through pycolmap, COLMAP's own fusion and Poisson meshing over a workspace
of true maps, and the package's metrics of a workspace's maps."""
import numpy as np
import pycolmap
import pytest
import torch

from colmap_helpers import write_colmap_model
from model_helpers import single_thread
from nassd.mvs.colmap_scores import score_workspace_maps
from nassd.mvs.colmap_workspace import map_path, poisson_mesh, stereo_fusion, write_dense_workspace
from nassd.mvs.colmap import read_colmap_model
from nassd.data.colmap_dense import read_array, read_depth_map, read_normal_map, write_array
from nassd.data.geometry import backproject
from nassd.data.io import write_rgb
from nassd.data.synthetic.photo import render_sequence
from nassd.evaluation.metrics import depth_metrics
from nassd.pictures.mesh_preview import render_mesh_preview
from nassd.data.ply import read_mesh_ply, read_ply, write_ply

_single_thread = pytest.fixture(scope="module", autouse=True)(single_thread)

HEIGHT, WIDTH, VIEWS = 60, 80, 4


def colmap_bytes(planes: np.ndarray) -> bytes:
    """A COLMAP array file by mat.h's definition: element (row, col, slice) at
    slice * W * H + row * W + col, after the header 'W&H&C&'."""
    channels, height, width = planes.shape
    flat = np.empty(channels * height * width, "<f4")
    for s in range(channels):
        for r in range(height):
            for c in range(width):
                flat[s * width * height + r * width + c] = planes[s, r, c]
    return f"{width}&{height}&{channels}&".encode() + flat.tobytes()


def distinct_planes(channels: int, height: int = 3, width: int = 5) -> np.ndarray:
    return (np.arange(channels * height * width, dtype=np.float32).reshape(
        channels, height, width) * 0.5 - 7)


@pytest.mark.parametrize("channels", [1, 3])
def test_the_file_layout_is_colmaps(tmp_path, channels):
    planes = distinct_planes(channels)
    (tmp_path / "theirs.bin").write_bytes(colmap_bytes(planes))
    assert np.array_equal(read_array(tmp_path / "theirs.bin"), planes)
    write_array(tmp_path / "ours.bin", planes)
    assert (tmp_path / "ours.bin").read_bytes() == colmap_bytes(planes)


def test_depth_and_normal_maps_round_trip_through_pycolmap(tmp_path):
    depth = distinct_planes(1)[0] + 10
    write_array(tmp_path / "ours.bin", depth)
    theirs = pycolmap.DepthMap()
    theirs.read(tmp_path / "ours.bin")
    assert (theirs.width, theirs.height) == (5, 3)
    assert np.array_equal(theirs.to_array(), depth)
    pycolmap.DepthMap.from_array(depth * 2, 0.0, 100.0).write(tmp_path / "theirs.bin")
    assert np.array_equal(read_depth_map(tmp_path / "theirs.bin"), depth * 2)
    normals = distinct_planes(3)
    write_array(tmp_path / "normals.bin", normals)
    theirs = pycolmap.NormalMap()
    theirs.read(tmp_path / "normals.bin")
    assert (theirs.width, theirs.height) == (5, 3)
    # (the layout of the channels is checked through COLMAP's fusion, below: pycolmap
    # 4.2.1's NormalMap.to_array copies the buffer as it is)
    assert np.array_equal(read_normal_map(tmp_path / "normals.bin"), normals)


def test_bad_files_say_what_is_wrong(tmp_path):
    (tmp_path / "text.bin").write_bytes(b"hello world")
    with pytest.raises(ValueError, match="not a COLMAP array file"):
        read_array(tmp_path / "text.bin")
    (tmp_path / "short.bin").write_bytes(colmap_bytes(distinct_planes(1))[:-4])
    with pytest.raises(ValueError, match="header says 5x3x1 = 15 floats"):
        read_array(tmp_path / "short.bin")
    write_array(tmp_path / "normals.bin", distinct_planes(3))
    with pytest.raises(ValueError, match="a depth map has 1 channel, this file has 3"):
        read_depth_map(tmp_path / "normals.bin")
    with pytest.raises(FileNotFoundError, match="no such COLMAP array file"):
        read_array(tmp_path / "none.bin")
    with pytest.raises(ValueError, match=r"expected a \(H, W\) or \(C, H, W\) array"):
        write_array(tmp_path / "x.bin", np.zeros((2, 2, 2, 2)))


@pytest.fixture(scope="module")
def true_views(tmp_path_factory):
    """A rendered sequence as images and a COLMAP model of its true poses: (sequence, views,
    model folder)."""
    root = tmp_path_factory.mktemp("views")
    sequence = render_sequence(1, VIEWS, HEIGHT, WIDTH)
    names = [f"{i:03d}.png" for i in range(VIEWS)]
    (root / "images").mkdir()
    K = torch.from_numpy(sequence["K"]).double()
    points = []
    for name, image, depth, P in zip(names, sequence["images"], sequence["depths"],
                                     sequence["poses"]):
        write_rgb(root / "images" / name, image)
        camera = backproject(torch.from_numpy(depth)[None, None].double(), K[None])[0]
        camera = camera.reshape(3, -1)[:, ::23].T.numpy()
        points.append((camera - P[:3, 3]) @ P[:3, :3])
    model = write_colmap_model(root / "sparse", sequence["K"], (HEIGHT, WIDTH),
                               sequence["poses"], np.concatenate(points), names, text=False)
    return sequence, read_colmap_model(model, root / "images"), model


def others(count: int) -> list[list[int]]:
    return [[j for j in range(count) if j != i] for i in range(count)]


def write_true_workspace(path, true_views, depth_factor=1.0, keep=None):
    sequence, views, model = true_views
    return write_dense_workspace(path, views, model,
                                 torch.from_numpy(sequence["depths"]) * depth_factor,
                                 torch.from_numpy(sequence["normals"]), others(VIEWS), keep)


def test_colmaps_fusion_and_meshing_run_on_a_workspace_of_true_maps(true_views, tmp_path):
    sequence, views, _ = true_views
    workspace = write_true_workspace(tmp_path / "dense", true_views)
    assert (workspace / "stereo" / "fusion.cfg").read_text().split() == views.names
    assert (workspace / "stereo" / "patch-match.cfg").read_text().splitlines()[:2] == [
        "000.png", "001.png, 002.png, 003.png"]
    assert (workspace / "images" / "002.png").read_bytes() == \
        views.image_paths[2].read_bytes()
    assert pycolmap.Reconstruction(workspace / "sparse").num_reg_images() == VIEWS
    count = stereo_fusion(workspace, workspace / "fused.ply", threads=1)
    cloud = read_ply(workspace / "fused.ply")
    assert count == len(cloud["x"]) > 500
    points = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1).astype(np.float64)
    normals = np.stack([cloud["nx"], cloud["ny"], cloud["nz"]], 1).astype(np.float64)
    # COLMAP read the maps as meant: the fused points lie on the true surface of view 0 and
    # their normals (camera frame -> world by COLMAP) are the true ones, which they would not
    # be with the channels of the normal maps in any other layout
    P, K = sequence["poses"][0], sequence["K"]
    camera = points @ P[:3, :3].T + P[:3, 3]
    u = np.round(camera[:, 0] / camera[:, 2] * K[0, 0] + K[0, 2]).astype(int)
    v = np.round(camera[:, 1] / camera[:, 2] * K[1, 1] + K[1, 2]).astype(int)
    seen = (u >= 0) & (u < WIDTH) & (v >= 0) & (v < HEIGHT) & (camera[:, 2] > 0)
    true_depth = sequence["depths"][0][v[seen], u[seen]]
    assert np.median(np.abs(camera[seen, 2] - true_depth) / true_depth) < 0.01
    true_normal = sequence["normals"][0][:, v[seen], u[seen]].T
    cosine = ((normals[seen] @ P[:3, :3].T) * true_normal).sum(1)
    assert np.median(np.degrees(np.arccos(np.clip(cosine, -1, 1)))) < 1.0
    mesh = poisson_mesh(workspace / "fused.ply", tmp_path / "mesh.ply", depth=7, trim=0,
                        threads=1)
    vertex, faces = read_mesh_ply(mesh)
    assert len(faces) > 100 and faces.max() < len(vertex["x"]) and {"red", "x"} <= set(vertex)
    picture = render_mesh_preview(tmp_path / "mesh.png",
                                  np.stack([vertex["x"], vertex["y"], vertex["z"]], 1), faces,
                                  sequence["poses"])
    assert picture.stat().st_size > 1000


def test_workspace_errors_name_the_argument(true_views, tmp_path):
    sequence, views, model = true_views
    depths = torch.from_numpy(sequence["depths"])
    normals = torch.from_numpy(sequence["normals"])
    with pytest.raises(ValueError, match=r"depths must be \(4, H, W\)"):
        write_dense_workspace(tmp_path, views, model, depths[:3], normals, others(VIEWS))
    with pytest.raises(ValueError, match=r"normals must be \(4, 3, 60, 80\)"):
        write_dense_workspace(tmp_path, views, model, depths, normals[:, :2], others(VIEWS))
    with pytest.raises(ValueError, match="sources must list"):
        write_dense_workspace(tmp_path, views, model, depths, normals, [[4]] * VIEWS)
    few = np.ones((4, 3), np.float32)
    write_ply(tmp_path / "few.ply", few, few.astype(np.uint8), few)
    with pytest.raises(ValueError, match="at least 32 points, this one has 4"):
        poisson_mesh(tmp_path / "few.ply", tmp_path / "mesh.ply")


def true_samples(sequence, size=None) -> dict:
    samples = {}
    for i in range(VIEWS):
        depth = torch.from_numpy(sequence["depths"][i])[None]
        normal = torch.from_numpy(sequence["normals"][i])
        if size is not None:                          # the sample at another resolution
            depth = torch.nn.functional.interpolate(depth[None], size, mode="nearest-exact")[0]
            normal = torch.nn.functional.interpolate(normal[None], size, mode="nearest-exact")[0]
        samples[f"{i:03d}.png"] = {"depth": depth, "normal": normal}
    return samples


def test_workspace_maps_are_scored_by_the_packages_metrics(true_views, tmp_path):
    sequence = true_views[0]
    # maps 5% too deep, in half the units of the samples, with the right half of every map empty
    keep = torch.zeros(VIEWS, HEIGHT, WIDTH, dtype=torch.bool)
    keep[..., :WIDTH // 2] = True
    workspace = write_true_workspace(tmp_path / "dense", true_views, 1.05 / 2, keep)
    scores = score_workspace_maps(workspace, true_samples(sequence), (0.1, 100.0), scale=2.0)
    summary = scores["summary"]["all"]
    left = torch.from_numpy(sequence["depths"][:, :, :WIDTH // 2])
    expected = [depth_metrics(view * 1.05, view, view > 0) for view in left]
    for key in ("abs_rel", "rmse", "delta_1_25"):                # the mean over the images
        assert summary[key] == pytest.approx(np.mean([e[key] for e in expected]), rel=1e-4)
    assert summary["abs_rel"] == pytest.approx(0.05, rel=1e-4)
    assert summary["normal_mean"] < 0.05 and summary["images"] == VIEWS
    assert summary["coverage"] == pytest.approx(0.5)
    assert all(row["coverage"] == pytest.approx(0.5) for row in scores["rows"])
    # a sample at another resolution reads the map by nearest neighbour: still 5% too deep
    half = score_workspace_maps(workspace, true_samples(sequence, (30, 40)), (0.1, 100.0), 2.0)
    assert half["summary"]["all"]["abs_rel"] == pytest.approx(0.05, rel=1e-4)
    with pytest.raises(ValueError, match="scale must be a positive number"):
        score_workspace_maps(workspace, true_samples(sequence), (0.1, 100.0), scale=0.0)


def test_a_model_without_normals_gets_normals_fitted_to_its_depth(true_views, tmp_path):
    from nassd.mvs.colmap_route import run_colmap_stages

    sequence, views, model = true_views
    laps = []
    summary = run_colmap_stages(tmp_path, views, model, torch.from_numpy(sequence["depths"]),
                                None, torch.from_numpy(sequence["K"]).expand(VIEWS, 3, 3),
                                others(VIEWS), torch.ones(VIEWS, HEIGHT, WIDTH, dtype=torch.bool),
                                workspace=True, mesh=False, lap=laps.append)
    assert laps == ["colmap_fusion"] and summary["colmap_fused_points"] > 500
    fitted = read_normal_map(map_path(tmp_path / "dense", "normal", "001.png"))
    cosine = (torch.from_numpy(fitted) * torch.from_numpy(sequence["normals"][1])).sum(0)
    assert float(cosine[cosine != 0].median()) > np.cos(np.radians(5))

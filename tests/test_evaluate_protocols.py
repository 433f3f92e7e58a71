"""``evaluate_model(..., protocol=...)`` against direct numpy transcriptions of each paper's code.

The fixtures are written here in the official formats with numpy and PIL (not the package's
writers): the DeMoN layout with the NAS release's normal files (stored with the release's own
sign, ``1 - 2 x`` decoding to the normal), SceneFlow PFM disparity, KITTI 16-bit PNG disparity,
and NAS's ScanNet pair lists. The expected numbers follow, line by line:

- NAS ``train.py`` ``validate_with_gt`` with ``loss_functions.compute_errors_test`` and
  ``compute_angles``; ``data_loader.py``'s normal decoding; ``train_sflow.py``'s SceneFlow mask;
- DPSNet ``test.py`` (an error array of N + 1 columns);
- PSMNet ``main.py`` ``test`` (``disp_true < 192``, test batches of 8).
"""
import json
import re

import numpy as np
import pytest
import torch
from PIL import Image

from cli_helpers import TINY_MODEL, run_cli
from nassd.evaluation import protocols
from nassd.training.checkpoint import save_checkpoint
from nassd.training.config import config_from_dict
from nassd.data import DemonDataset, Kitti2015Dataset, SceneFlowDataset
from nassd.data.normal_files import read_nas_normal
from nassd.data.scannet_pairs import NASScanNetDataset
from nassd.data.datasets import ResizedDataset, build_dataset
from nassd.evaluation.evaluator import evaluate_model
from nassd.models import NASModel
from nassd.models.mvdnet import MVDNetOutput

H, W = 12, 16
CPU = torch.device("cpu")
SWEEP = (0.5, 32.0)                       # mindepth 0.5, 64 planes
K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]])
P_RECT_02 = "7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03"
P_RECT_03 = "7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 0 0 1 2.729905e-03"


class Replay(torch.nn.Module):
    """A model that returns given (depth (H, W), normal (H, W, 3) or None) maps in call order."""

    def __init__(self, predictions):
        super().__init__()
        self.predictions, self.calls = predictions, 0

    def forward(self, ref_image, src_images, K, src_T_ref, return_probability=False):
        depth, normal = self.predictions[self.calls]
        self.calls += 1
        depth = torch.from_numpy(np.asarray(depth, np.float32))[None, None]
        if normal is not None:
            normal = torch.from_numpy(np.asarray(normal, np.float32)).permute(2, 0, 1)[None]
        return MVDNetOutput(depth_init=depth, depth=depth, normal=normal)


def evaluate(predictions, dataset, depth_range=SWEEP, stereo=False, **kwargs):
    return evaluate_model(Replay(predictions), ResizedDataset(dataset), CPU, depth_range,
                          stereo=stereo, progress=False, **kwargs).summary["all"]


# ---- fixtures in the official formats ----------------------------------------------------------

def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def camera_facing_normals(rng):
    """Unit normals facing the camera (n . ray < 0), a grazing wall in the left columns: its
    normal points along the viewing direction's side, so n_z > 0 there."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    n = unit(rng.normal(size=(H, W, 3)) * 0.2 + np.array([0.0, 0.0, -1.0]))
    n[:, :3] = unit(np.array([1.0, 0.0, 0.15]))          # the wall, seen edge-on at u <= 2
    assert ((n * rays).sum(-1) < 0).all()
    return n


def write_demon_scene(root, name, depths, normals=None, rng=None):
    """A DeMoN-layout scene (PNG frames, .npy depth, cam.txt, poses.txt) and NAS normal files
    ``new_normals/<scene>/NNNN_normal.npy``: float16 ``x`` with ``1 - 2 x`` the normal (the
    release's loader decodes them so), 0.5 where there is no normal."""
    scene = root / name
    scene.mkdir(parents=True)
    rng = rng or np.random.default_rng(0)
    poses = []
    for i, depth in enumerate(depths):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(scene / f"{i:04d}.png")
        np.save(scene / f"{i:04d}.npy", depth.astype(np.float32))
        poses.append(np.hstack([np.eye(3), [[0.1 * i], [0.0], [0.0]]]).reshape(-1))
    np.savetxt(scene / "cam.txt", K)
    np.savetxt(scene / "poses.txt", np.array(poses))
    for i, normal in enumerate(normals or []):
        (root / "new_normals" / name).mkdir(parents=True, exist_ok=True)
        encoded = np.where(np.isnan(normal), 0.5, (1.0 - normal) / 2.0).astype(np.float16)
        np.save(root / "new_normals" / name / f"{i:04d}_normal.npy", encoded)
    with open(root / "test.txt", "a") as listing:
        listing.write(name + "\n")


def depth_map(rng, low=0.3, high=40.0):
    depth = rng.uniform(low, high, (H, W))
    depth[rng.random((H, W)) < 0.1] = 0.0                # no value
    return depth


def write_normal_set(root):
    """Two scenes of two frames; frame 1 of scene b lies beyond the sweep range entirely."""
    rng = np.random.default_rng(3)
    truth, depths = {}, {}
    for name in ("a", "b"):
        frames, normals = [depth_map(rng), depth_map(rng)], []
        if name == "b":
            frames[1] = np.full((H, W), 40.0)
        for frame in range(2):
            n = camera_facing_normals(rng)
            n[rng.random((H, W)) < 0.2 * (frame + 1)] = np.nan      # no normal, more in frame 1
            normals.append(n)
        write_demon_scene(root, name, frames, normals, rng)
        for frame in range(2):
            truth[name, frame], depths[name, frame] = normals[frame], frames[frame]
    return truth, depths


def predictions_for(truth, depths, rng):
    """Noisy depth and normals, a third of the normals negated (a sign-free angle ignores it)."""
    out = []
    for key in sorted(truth):
        depth = np.clip(depths[key] * rng.uniform(0.8, 1.25, (H, W)), 0.1, None)
        normal = unit(np.nan_to_num(truth[key], nan=0.3) + rng.normal(size=(H, W, 3)) * 0.3)
        normal[rng.random((H, W)) < 0.33] *= -1
        out.append((depth.astype(np.float32), normal.astype(np.float32)))
    return out


def write_pfm(path, array):
    """Little-endian one-channel PFM, rows bottom-up."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = f"Pf\n{array.shape[1]} {array.shape[0]}\n-1.0\n".encode()
    path.write_bytes(header + np.ascontiguousarray(array[::-1], "<f4").tobytes())


def write_sceneflow(root, rng):
    """Ten test frames (nine at f = 1050, one in a 15 mm scene at f = 450): disparities of
    0.6-180 px with 2-15% above 192 px, a few in (192, 192.66) and below 1.0034 px."""
    frames = [f"TEST/A/0000/left/{i:04d}" for i in range(6, 15)]
    frames.append("TEST/15mm_focallength/scene_forwards/fast/left/0001")
    truth = {}
    for frame in frames:
        disparity = rng.uniform(1.5, 180.0, (H, W))
        share = rng.uniform(0.02, 0.15)
        far = rng.random((H, W)) < share
        disparity[far] = rng.uniform(192.0, 300.0, far.sum())
        disparity[rng.random((H, W)) < 0.03] = rng.uniform(192.05, 192.6)
        disparity[rng.random((H, W)) < 0.03] = 0.6
        for side in ("left", "right"):
            path = root / "frames_finalpass" / frame.replace("/left/", f"/{side}/")
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(f"{path}.png")
        write_pfm(root / "disparity" / f"{frame}.pfm", disparity.astype(np.float32))
        truth[frame] = disparity.astype(np.float32)
    return truth


def sceneflow_predictions(dataset, truth, rng):
    """Per frame in the data set's order: (ground-truth disparity, focal, predicted depth),
    the prediction 100 px short beyond 193 px."""
    out = []
    for left in dataset.lefts:
        frame = left.relative_to(dataset.root / "frames_finalpass").with_suffix("").as_posix()
        gt = truth[frame].astype(np.float64)
        focal = 450.0 if "15mm" in frame else 1050.0
        predicted = np.where(gt > 193, gt - 100, gt + rng.normal(0, 0.7, gt.shape))
        out.append((gt, focal, (focal / np.clip(predicted, 0.3, None)).astype(np.float32)))
    return out


# ---- the papers' rules, transcribed ------------------------------------------------------------

def compute_errors_test(gt, pred):
    """NAS / DPSNet loss_functions.compute_errors_test."""
    thresh = np.maximum(gt / pred, pred / gt)
    return np.array([np.mean(np.abs(gt - pred) / gt), np.mean(np.abs(gt - pred)),
                     np.mean((gt - pred) ** 2 / gt), np.sqrt(((gt - pred) ** 2).mean()),
                     np.sqrt(((np.log(gt) - np.log(pred)) ** 2).mean()),
                     (thresh < 1.25).mean(), (thresh < 1.25 ** 2).mean(), (thresh < 1.25 ** 3).mean()])


def nas_decode(encoded):
    """NAS data_loader.py: gt_nmap = 1 - gt_nmap*2; gt_nmap[:,:,2] = abs(gt_nmap[:,:,2])*-1."""
    gt = 1 - encoded.astype(np.float32) * 2
    gt[:, :, 2] = np.abs(gt[:, :, 2]) * -1
    return gt


def nas_angles(gt, pred):
    """NAS loss_functions.compute_angles: acos(clamp(|sum(n1 * n2)|)) in degrees."""
    dot = np.abs(np.sum(gt.astype(np.float64) * pred, axis=2))
    return np.arccos(np.clip(dot, -1, 1)) / np.pi * 180


def load_encoded(root, name, frame):
    return np.load(root / "new_normals" / name / f"{frame:04d}_normal.npy")


# ---- the tests ---------------------------------------------------------------------------------

def test_nas_normals_sign_free_per_image_any_ground_truth_normal(tmp_path):
    truth, depths = write_normal_set(tmp_path)
    predictions = predictions_for(truth, depths, np.random.default_rng(4))
    dataset = DemonDataset(tmp_path, "test", normal_decoding="nas")
    summary = evaluate(predictions, dataset, protocol="nas")
    # train.py validate_with_gt: images without a depth in [mindepth, nlabel * mindepth] are
    # skipped (normals too); the angle mask is any non-zero ground-truth component.
    errors, angles = [], []
    for (name, frame), (pred_depth, pred_normal) in zip(sorted(truth), predictions):
        gt = depths[name, frame].astype(np.float32)
        mask = (gt <= SWEEP[1]) & (gt >= SWEEP[0]) & (gt == gt)
        if not mask.any():
            continue
        errors.append(compute_errors_test(gt[mask].astype(np.float64),
                                          pred_depth[mask].astype(np.float64)))
        gt_nmap = nas_decode(load_encoded(tmp_path, name, frame))
        n_mask = (gt_nmap != 0)
        n_mask = n_mask[:, :, 0] | n_mask[:, :, 1] | n_mask[:, :, 2]
        angles.append(nas_angles(gt_nmap, pred_normal)[n_mask].mean())
    assert len(angles) == 3 and summary["images"] == 3
    assert summary["normal_mean"] == pytest.approx(np.mean(angles), rel=1e-6, abs=1e-6)
    for key, value in zip(protocols.PAPER_DEPTH_KEYS, np.mean(errors, axis=0)):
        assert summary[key] == pytest.approx(value, rel=1e-6, abs=1e-6), key
    # NAS's code reports its depth errors and the mean angle, nothing else.
    assert set(summary) == {*protocols.PAPER_DEPTH_KEYS, "normal_mean", "images"}


def test_default_protocol_is_unchanged(tmp_path):
    # nassd: camera-facing decoding, the signed angle, pixels pooled over the images, only
    # where the depth is in the sweep range; depth as before. Same with protocol="nassd".
    truth, depths = write_normal_set(tmp_path)
    predictions = predictions_for(truth, depths, np.random.default_rng(4))
    default = evaluate(predictions, DemonDataset(tmp_path, "test"))
    named = evaluate(predictions, DemonDataset(tmp_path, "test"), protocol="nassd")
    assert default == named
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    pooled, abs_rel = [], []
    for (name, frame), (pred_depth, pred_normal) in zip(sorted(truth), predictions):
        gt = depths[name, frame]
        mask = (gt >= SWEEP[0]) & (gt <= SWEEP[1])
        if not mask.any():
            continue
        abs_rel.append(np.mean(np.abs(pred_depth[mask] - gt[mask]) / gt[mask]))
        n = load_encoded(tmp_path, name, frame).astype(np.float64) * 2 - 1
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        n = np.where(np.abs(length - 1) < 0.1, n / np.maximum(length, 1e-6), 0.0)
        n = np.where((n * rays).sum(-1, keepdims=True) > 0, -n, n)
        has = mask & (np.linalg.norm(n, axis=-1) > 0)
        cosine = (n * pred_normal).sum(-1) / np.linalg.norm(pred_normal, axis=-1)
        pooled.extend(np.degrees(np.arccos(np.clip(cosine[has], -1, 1))))
    assert default["normal_mean"] == pytest.approx(np.mean(pooled), rel=1e-5)
    assert default["abs_rel"] == pytest.approx(np.mean(abs_rel), rel=1e-6)
    assert {"normal_median", "normal_pct_11_25", "abs_inv", "sc_inv"} <= set(default)
    # The two definitions differ by degrees on this set (issue 32's case 2).
    nas = evaluate(predictions, DemonDataset(tmp_path, "test", normal_decoding="nas"),
                   protocol="nas")
    assert abs(nas["normal_mean"] - default["normal_mean"]) > 1.0


def test_nas_decoding_reflects_z_where_nassd_faces_the_camera(tmp_path):
    truth, _ = write_normal_set(tmp_path)
    path = tmp_path / "new_normals" / "a" / "0000_normal.npy"
    nas = read_nas_normal(path, torch.from_numpy(K), (H, W), decoding="nas").permute(1, 2, 0)
    np.testing.assert_array_equal(nas.numpy(), nas_decode(np.load(path)))
    camera = read_nas_normal(path, torch.from_numpy(K), (H, W)).permute(1, 2, 0).numpy()
    # The grazing wall (n_z > 0 facing the camera): nassd's decoding is the true normal,
    # NAS's is its reflection in z, acos(|1 - 2 n_z^2|) = 17 degrees off here.
    has = ~np.isnan(truth["a", 0][:, :3, 0])
    wall = truth["a", 0][:, :3][has]
    assert has.sum() > 20
    np.testing.assert_allclose(camera[:, :3][has], wall, atol=2e-3)
    off = np.degrees(np.arccos(np.abs((nas.numpy()[:, :3][has] * wall).sum(-1))))
    np.testing.assert_allclose(off, np.degrees(np.arccos(1 - 2 * wall[..., 2] ** 2)), atol=0.2)
    assert off.min() > 16.0
    with pytest.raises(ValueError, match="normal decoding must be one of camera, nas"):
        read_nas_normal(path, torch.from_numpy(K), (H, W), decoding="flip")


def test_dpsnet_divides_by_n_plus_one(tmp_path):
    rng = np.random.default_rng(8)
    depths = [depth_map(rng, 0.2, 25.0) for _ in range(3)]
    write_demon_scene(tmp_path, "s", depths, rng=rng)
    predictions = [((d * rng.uniform(0.8, 1.25, d.shape)).clip(0.1).astype(np.float32), None)
                   for d in depths]
    dataset = DemonDataset(tmp_path, "test")
    summary = evaluate(predictions, dataset, (0.5, 10.0), protocol="dpsnet")
    # test.py: errors = np.zeros((2, 8, int(len(val_loader)/print_freq)+1)); mean over axis 2.
    errors = np.zeros((8, len(depths) + 1))
    for i, (gt, (pred, _)) in enumerate(zip(depths, predictions)):
        gt = gt.astype(np.float32)
        mask = (gt <= 10.0) & (gt >= 0.5) & (gt == gt)
        errors[:, i] = compute_errors_test(gt[mask].astype(np.float64), pred[mask].astype(np.float64))
    for key, value in zip(protocols.PAPER_DEPTH_KEYS, errors.mean(1)):
        assert summary[key] == pytest.approx(value, rel=1e-6, abs=1e-6), key
    assert set(summary) == {*protocols.PAPER_DEPTH_KEYS, "images"}
    # Issue 32's case 4: N / (N + 1) of the true mean, which nassd's --max-depth gives.
    true_mean = evaluate(predictions, DemonDataset(tmp_path, "test"), (0.5, 10.0))
    assert summary["abs_rel"] == pytest.approx(true_mean["abs_rel"] * 3 / 4, rel=1e-9)


def test_sceneflow_epe_by_psmnet_and_nas_rules(tmp_path):
    rng = np.random.default_rng(11)
    truth = write_sceneflow(tmp_path, rng)
    dataset = SceneFlowDataset(tmp_path, subset="TEST")
    frames = sceneflow_predictions(dataset, truth, rng)
    replay = [(depth, None) for _, _, depth in frames]
    pred_disparity = [focal / depth.astype(np.float64) for _, focal, depth in frames]

    psmnet = evaluate(replay, dataset, stereo=True, protocol="psmnet")
    # main.py test(): per batch of 8, mean |output - disp_true| over disp_true < 192 (0 if
    # none); the total divided by len(TestImgLoader).
    total, batches = 0.0, range(0, len(frames), 8)
    for start in batches:
        gt = np.stack([f[0] for f in frames[start:start + 8]])
        output = np.stack(pred_disparity[start:start + 8])
        mask = gt < 192
        total += np.mean(np.abs(output[mask] - gt[mask])) if mask.any() else 0
    assert len(batches) == 2
    assert psmnet["epe"] == pytest.approx(total / len(batches), rel=1e-6)

    nas = evaluate(replay, dataset, stereo=True, protocol="nas")
    # train_sflow.py: factor = f / 1050; mask = depth <= nlabel*mindepth*factor*3 and
    # depth >= mindepth*factor, depth = f / disparity; abs_diff of the disparities per image.
    epe = []
    for (gt, focal, _), output in zip(frames, pred_disparity):
        depth = (focal / gt.astype(np.float32)).astype(np.float32)
        factor = focal / 1050.0
        mask = (depth <= 64 * 5.45 * factor * 3) & (depth >= 5.45 * factor) & (depth == depth)
        epe.append(np.mean(np.abs(gt[mask] - output[mask])))
    assert nas["epe"] == pytest.approx(np.mean(epe), rel=1e-6)
    assert set(nas) == {"epe", "images"}

    nassd = evaluate(replay, dataset, stereo=True)
    every = np.mean([np.abs(output - gt).mean() for (gt, _, _), output in zip(frames, pred_disparity)])
    assert nassd["epe"] == pytest.approx(every, rel=1e-5)
    # Issue 32's case 1: the pixels beyond 192 px dominate nassd's score, not the papers'.
    assert nassd["epe"] > 4 * psmnet["epe"] and nassd["epe"] > 4 * nas["epe"]
    assert psmnet["epe"] != pytest.approx(nas["epe"], rel=1e-3)


def test_kitti_stays_uncapped_in_every_protocol(tmp_path):
    rng = np.random.default_rng(2)
    for folder in ("image_2", "image_3", "disp_occ_0", "calib_cam_to_cam"):
        (tmp_path / folder).mkdir()
    truths = []
    for index in range(2):
        name = f"{index:06d}_10.png"
        for folder in ("image_2", "image_3"):
            Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(tmp_path / folder / name)
        encoded = np.round(rng.uniform(5, 250, (H, W)) * 256).astype(np.uint16)
        encoded[rng.random((H, W)) > 0.6] = 0
        Image.fromarray(encoded).save(tmp_path / "disp_occ_0" / name)
        (tmp_path / "calib_cam_to_cam" / f"{index:06d}.txt").write_text(
            f"P_rect_02: {P_RECT_02}\nP_rect_03: {P_RECT_03}\n")
        truths.append(encoded.astype(np.float64) / 256.0)
    P2, P3 = (np.array(p.split(), float).reshape(3, 4) for p in (P_RECT_02, P_RECT_03))
    focal_baseline = P2[0, 0] * (np.linalg.solve(P2[:, :3], P2[:, 3] - P3[:, 3]))[0]
    predicted = [np.where(gt > 0, gt + rng.normal(0, 4, gt.shape), 10.0) for gt in truths]
    replay = [((focal_baseline / p.clip(1)).astype(np.float32), None) for p in predicted]
    dataset = Kitti2015Dataset(tmp_path)
    epe = np.mean([np.abs(p.clip(1) - gt)[gt > 0].mean() for p, gt in zip(predicted, truths)])
    assert sum((gt > 192).sum() for gt in truths) > 10
    for protocol in protocols.PROTOCOLS:
        if protocol == "dpsnet":
            continue
        summary = evaluate(list(replay), dataset, stereo=True, protocol=protocol)
        assert summary["epe"] == pytest.approx(epe, rel=1e-4), protocol
        assert summary["disparity_pixels"] == sum(int((gt > 0).sum()) for gt in truths)


def test_nas_scannet_pair_list(tmp_path):
    # The release's scannet/ folder: new_orders/test/testnew_orders_v.list, and per scene
    # color/NNNN.jpg, depth/NNNN.npy (mm), pose/NNNN.txt (camera-to-world), intrinsics.
    rng = np.random.default_rng(6)
    poses = {}
    for scene in ("scene0707_00", "scene0708_00"):
        base = tmp_path / "test" / scene
        for folder in ("color", "depth", "pose", "intrinsic"):
            (base / folder).mkdir(parents=True)
        intrinsic = np.eye(4)
        intrinsic[:3, :3] = K
        np.savetxt(base / "intrinsic" / "intrinsic_depth.txt", intrinsic)
        for frame in ("0010", "0020", "0030"):
            Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(
                base / "color" / f"{frame}.jpg")
            np.save(base / "depth" / f"{frame}.npy", rng.uniform(500, 4000, (H, W)))
            angle = rng.uniform(-0.2, 0.2)
            pose = np.eye(4)
            pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                            [-np.sin(angle), 0, np.cos(angle)]]
            pose[:3, 3] = rng.normal(size=3)
            np.savetxt(base / "pose" / f"{frame}.txt", pose)
            poses[scene, frame] = pose
    (tmp_path / "normals" / "test" / "scene0708_00").mkdir(parents=True)
    normal = unit(rng.normal(size=(H, W, 3)))
    np.save(tmp_path / "normals" / "test" / "scene0708_00" / "0030_normal.npy",
            ((1 - normal) / 2).astype(np.float16))
    # NAS's loader takes the scene from characters [2:-9] of the reference field and the frame
    # from [-9:-5]; the last 5 characters are not read. Unsorted, as the loader sorts them.
    (tmp_path / "new_orders" / "test").mkdir(parents=True)
    (tmp_path / "new_orders" / "test" / "testnew_orders_v.list").write_text(
        "./scene0708_00/0030.jpeg 0010\n./scene0707_00/0020.jpeg 0030\n"
        "./scene0707_00/0010.jpeg 0020\n")
    dataset = build_dataset("scannet", tmp_path, "test", normal_decoding="nas")
    assert isinstance(dataset, NASScanNetDataset) and len(dataset) == 3
    expected = [("scene0707_00", "0010", "0020"), ("scene0707_00", "0020", "0030"),
                ("scene0708_00", "0030", "0010")]
    for sample, (scene, ref, src) in zip(dataset, expected):
        base = tmp_path / "test" / scene
        # pose_rel = inv(p_src) @ pose_tgt
        np.testing.assert_allclose(sample["src_T_ref"][0].numpy(),
                                   np.linalg.inv(poses[scene, src]) @ poses[scene, ref], atol=1e-5)
        np.testing.assert_allclose(sample["depth"][0].numpy(),
                                   np.load(base / "depth" / f"{ref}.npy") / 1000.0, rtol=1e-6)
        np.testing.assert_array_equal(sample["K"].numpy(), K.astype(np.float32))
    np.testing.assert_array_equal(dataset[2]["normal"].permute(1, 2, 0).numpy(),
                                  nas_decode(((1 - normal) / 2).astype(np.float16)))
    assert dataset.samples_with_normals == 1 and not dataset[0]["normal"].any()
    # --require-normals: the two pairs of scene0707_00 have none, the first one's file is named
    missing = tmp_path / "normals" / "test" / "scene0707_00" / "0010_normal.npy"
    with pytest.raises(FileNotFoundError, match=f"2 of 3 samples have no normal file "
                                                f"\\(the first: {re.escape(str(missing))}\\)"):
        build_dataset("scannet", tmp_path, "test", require_normals=True)
    missing.parent.mkdir()
    for frame in ("0010", "0020"):
        np.save(missing.with_name(f"{frame}_normal.npy"), ((1 - normal) / 2).astype(np.float16))
    required = build_dataset("scannet", tmp_path, "test", require_normals=True)
    assert required.samples_with_normals == 3
    (tmp_path / "new_orders" / "test" / "testnew_orders_v.list").write_text("./s 0010\n")
    with pytest.raises(ValueError, match="testnew_orders_v.list:1: expected './<scene>/'"):
        build_dataset("scannet", tmp_path, "test")


def test_protocol_errors(tmp_path):
    truth, depths = write_normal_set(tmp_path)
    predictions = predictions_for(truth, depths, np.random.default_rng(4))
    with pytest.raises(ValueError, match="--protocol: expected one of nassd, nas, dpsnet, psmnet"):
        evaluate(predictions, DemonDataset(tmp_path, "test"), protocol="demon")
    with pytest.raises(ValueError, match="--protocol nas reads normal files with "
                                         "normal_decoding='nas'"):
        evaluate(predictions, DemonDataset(tmp_path, "test"), protocol="nas")
    with pytest.raises(ValueError, match="--protocol nassd reads normal files with "
                                         "normal_decoding='camera'"):
        evaluate(predictions, DemonDataset(tmp_path, "test", normal_decoding="nas"))
    with pytest.raises(ValueError, match="psmnet scores rectified stereo disparity only"):
        evaluate(predictions, DemonDataset(tmp_path, "test"), protocol="psmnet")
    assert protocols.depth_range("dpsnet", 0.5, 64) == (0.5, 10.0)
    assert protocols.depth_range("dpsnet", 0.5, 64, 4.0) == (0.5, 4.0)
    assert protocols.depth_range("nas", 0.5, 64) == (0.5, 32.0)
    with pytest.raises(ValueError, match="--max-depth: protocol 'nas' scores the sweep range"):
        protocols.depth_range("nas", 0.5, 64, 10.0)


def test_evaluate_command_records_the_protocol(tmp_path, capsys):
    config = config_from_dict({"model": TINY_MODEL})
    torch.manual_seed(0)
    model = NASModel.build(**config.model.build_kwargs())
    checkpoint = save_checkpoint({"step": 0, "config": config.to_dict(),
                                  "model": model.state_dict()}, tmp_path / "tiny.pt")
    rng = np.random.default_rng(1)
    write_demon_scene(tmp_path / "data", "s", [depth_map(rng, 0.6, 3.0) for _ in range(2)], rng=rng)
    for protocol in ("nassd", "dpsnet"):
        out = tmp_path / protocol
        assert run_cli("evaluate", "--checkpoint", checkpoint, "--data", f"demon={tmp_path / 'data'}",
                       "--ops", "reference", "--out-dir", out, "--no-progress",
                       "--protocol", protocol) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["protocol"] == protocol
        assert metrics["depth_range"] == ([0.5, 4.0] if protocol == "nassd" else [0.5, 10.0])
    nassd = json.loads((tmp_path / "nassd" / "metrics.json").read_text())["results"]["demon"]["all"]
    dpsnet = json.loads((tmp_path / "dpsnet" / "metrics.json").read_text())["results"]["demon"]["all"]
    assert "abs_inv" in nassd and "abs_inv" not in dpsnet
    # Both ranges hold every depth: DPSNet's divisor alone makes it 2/3 of the mean.
    assert dpsnet["abs_rel"] == pytest.approx(nassd["abs_rel"] * 2 / 3, rel=1e-9)
    assert run_cli("evaluate", "--checkpoint", checkpoint, "--data", f"demon={tmp_path / 'data'}",
                   "--out-dir", tmp_path / "bad", "--protocol", "nas", "--max-depth", "5") == 1
    assert "--max-depth: protocol 'nas' scores the sweep range" in capsys.readouterr().err

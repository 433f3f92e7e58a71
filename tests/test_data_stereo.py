import numpy as np
import pytest
import torch
from PIL import Image

from data_helpers import devkit_d1, mean_abs_error, warp_to_reference
from nassd.data.io import write_pfm, write_png16
from nassd.data.kitti import Kitti2015Dataset, read_kitti_calibration
from nassd.data.sceneflow import SceneFlowDataset
from nassd.data.datasets import ResizedDataset
from nassd.evaluation.evaluator import evaluate_model
from nassd.models.mvdnet import MVDNetOutput

H, W, SHIFT = 40, 64, 4
P_RECT_02 = "7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03"
P_RECT_03 = "7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 0 0 1 2.729905e-03"


def textured_pair():
    """A left image and the right view of a fronto-parallel scene at constant disparity SHIFT:
    a point at column u in the left image is at u - SHIFT in the right one."""
    rng = np.random.default_rng(0)
    wide = np.kron(rng.integers(0, 255, (H // 4, (W + SHIFT) // 4 + 1, 3)), np.ones((4, 4, 1)))
    wide = wide.astype(np.uint8)[:H]
    return wide[:, :W].copy(), wide[:, SHIFT:SHIFT + W].copy()  # right(x) = left(x + SHIFT)


def write_sceneflow(root):
    left, right = textured_pair()
    base = root / "frames_finalpass" / "TRAIN" / "A" / "0000"
    for side, image in (("left", left), ("right", right)):
        (base / side).mkdir(parents=True)
        Image.fromarray(image).save(base / side / "0006.png")
    (root / "disparity" / "TRAIN" / "A" / "0000" / "left").mkdir(parents=True)
    disparity = np.full((H, W), float(SHIFT), np.float32)
    disparity[0, 0] = 0.0
    write_pfm(root / "disparity" / "TRAIN" / "A" / "0000" / "left" / "0006.pfm", disparity)
    return root


def right_to_left_error(sample):
    warped, valid = warp_to_reference(sample["src_images"][0], sample["depth"], sample["K"],
                                      sample["src_T_ref"][0])
    return mean_abs_error(warped, sample["ref_image"], valid), valid


def test_sceneflow_depth_pose_and_alignment(tmp_path):
    dataset = SceneFlowDataset(write_sceneflow(tmp_path), subset="TRAIN", focal=1050.0, baseline=1.0)
    assert len(dataset) == 1
    sample = dataset[0]
    torch.testing.assert_close(sample["K"], torch.tensor([[1050.0, 0, 31.5], [0, 1050.0, 19.5], [0, 0, 1]]))
    assert sample["depth"][0, 0, 0] == 0, "zero disparity is no depth"
    torch.testing.assert_close(sample["depth"][0, 1:, 1:], torch.full((H - 1, W - 1), 1050.0 / SHIFT))
    expected_pose = torch.eye(4)
    expected_pose[0, 3] = -1.0
    torch.testing.assert_close(sample["src_T_ref"][0], expected_pose)
    error, valid = right_to_left_error(sample)
    assert valid.float().mean() > 0.9 and error < 1e-5


def test_sceneflow_missing_and_bad_files(tmp_path):
    root = write_sceneflow(tmp_path)
    pfm = root / "disparity" / "TRAIN" / "A" / "0000" / "left" / "0006.pfm"
    write_pfm(pfm, np.ones((H, W + 1), np.float32))
    with pytest.raises(ValueError, match="0006.pfm"):
        SceneFlowDataset(root)[0]
    pfm.unlink()
    with pytest.raises(FileNotFoundError, match="0006.pfm"):
        SceneFlowDataset(root)
    with pytest.raises(FileNotFoundError, match="frames_finalpass"):
        SceneFlowDataset(tmp_path / "nothing")


def write_kitti(root, calib=f"P_rect_02: {P_RECT_02}\nP_rect_03: {P_RECT_03}\n"):
    left, right = textured_pair()
    for folder, image in (("image_2", left), ("image_3", right)):
        (root / folder).mkdir(parents=True)
        Image.fromarray(image).save(root / folder / "000000_10.png")
    disparity = np.full((H, W), SHIFT * 256, np.uint16)
    disparity[::3] = 0                              # sparse: rows without ground truth
    disparity[1, 1] = 1000                          # 1000 / 256 = 3.90625 px
    (root / "disp_occ_0").mkdir()
    write_png16(root / "disp_occ_0" / "000000_10.png", disparity)
    (root / "calib_cam_to_cam").mkdir()
    (root / "calib_cam_to_cam" / "000000.txt").write_text("calib_time: 09-Jan-2012\n" + calib)
    return root


def test_kitti_calibration_depth_and_alignment(tmp_path):
    dataset = Kitti2015Dataset(write_kitti(tmp_path))
    K, baseline = read_kitti_calibration(tmp_path / "calib_cam_to_cam" / "000000.txt")
    assert baseline == pytest.approx(0.5327, abs=1e-4)      # KITTI's 0.54 m rig
    sample = dataset[0]
    torch.testing.assert_close(sample["K"], torch.from_numpy(K).float())
    f = 721.5377
    depth = sample["depth"][0]
    assert (depth[::3] == 0).all()
    assert depth[1, 1] == pytest.approx(f * baseline / 3.90625, rel=1e-6)
    assert depth[2, 5] == pytest.approx(f * baseline / SHIFT, rel=1e-6)
    assert sample["src_T_ref"][0, 0, 3] == pytest.approx(-baseline)
    error, valid = right_to_left_error(sample)
    assert error < 0.01


def test_kitti_bad_calibration_and_sizes(tmp_path):
    write_kitti(tmp_path / "a", calib=f"P_rect_02: {P_RECT_02}\n")
    with pytest.raises(ValueError, match="000000.txt: missing P_rect_03"):
        Kitti2015Dataset(tmp_path / "a")[0]
    write_kitti(tmp_path / "b")
    write_png16(tmp_path / "b" / "disp_occ_0" / "000000_10.png", np.zeros((H, W - 1), np.uint16))
    with pytest.raises(ValueError, match="disp_occ_0/000000_10.png"):
        Kitti2015Dataset(tmp_path / "b")[0]
    write_kitti(tmp_path / "c")
    (tmp_path / "c" / "calib_cam_to_cam" / "000000.txt").unlink()
    with pytest.raises(FileNotFoundError, match="000000.txt"):
        Kitti2015Dataset(tmp_path / "c")[0]


# The tests below write every file themselves, in the data sets' own formats.

def write_pfm_bytes(path, disparity):
    """SceneFlow's PFM: "Pf", "W H", a negative scale (little-endian), rows bottom to top."""
    height, width = disparity.shape
    header = f"Pf\n{width} {height}\n-1.0\n".encode()
    path.write_bytes(header + np.ascontiguousarray(disparity[::-1], dtype="<f4").tobytes())


def test_sceneflow_driving_15mm_scenes_have_a_450_px_focal_length(tmp_path):
    left, right = textured_pair()
    for lens in ("15mm_focallength", "35mm_focallength"):
        part = f"TRAIN/{lens}/scene_forwards/fast"
        for side, image in (("left", left), ("right", right)):
            (tmp_path / "frames_finalpass" / part / side).mkdir(parents=True)
            Image.fromarray(image).save(tmp_path / "frames_finalpass" / part / side / "0001.png")
        (tmp_path / "disparity" / part / "left").mkdir(parents=True)
        write_pfm_bytes(tmp_path / "disparity" / part / "left" / "0001.pfm",
                        np.full((H, W), float(SHIFT), np.float32))
    dataset = SceneFlowDataset(tmp_path, subset="TRAIN")
    assert [p.parts[-5] for p in dataset.lefts] == ["15mm_focallength", "35mm_focallength"]
    for sample, focal in zip(dataset, (450.0, 1050.0)):
        assert sample["K"][0, 0] == focal and sample["K"][1, 1] == focal
        torch.testing.assert_close(sample["depth"], torch.full((1, H, W), focal / SHIFT))
        error, valid = right_to_left_error(sample)     # the pair still lines up
        assert valid.float().mean() > 0.9 and error < 1e-5
    assert SceneFlowDataset(tmp_path, subset="TRAIN", focal=1050.0)[0]["K"][0, 0] == 1050.0


class ConstantDisparity(torch.nn.Module):
    """Predicts one disparity everywhere (depth f b / d); checks that it gets a size the
    network accepts."""

    disparity = 10.0

    def forward(self, ref_image, src_images, K, src_T_ref, return_probability=False):
        assert ref_image.shape[-2] % 4 == 0 and ref_image.shape[-1] % 4 == 0
        focal_baseline = K[:, 0, 0] * -src_T_ref[:, 0, 0, 3]
        depth = (focal_baseline / self.disparity).view(-1, 1, 1, 1)
        depth = depth.expand(ref_image.shape[0], 1, *ref_image.shape[-2:])
        return MVDNetOutput(depth_init=depth, depth=depth)


def test_kitti_is_scored_at_native_resolution_with_the_devkits_d1(tmp_path):
    # KITTI's 1242x375 is no multiple of 4; nor is this 42x15. Two images with different
    # numbers of valid pixels, 16-bit PNG disparity * 256 written here with PIL.
    height, width = 15, 42
    rng = np.random.default_rng(7)
    calib = f"P_rect_02: {P_RECT_02}\nP_rect_03: {P_RECT_03}\n"
    for folder in ("image_2", "image_3", "disp_occ_0", "calib_cam_to_cam"):
        (tmp_path / folder).mkdir()
    truths = []
    for index, density in ((0, 0.2), (1, 0.9)):
        name = f"{index:06d}_10.png"
        for folder in ("image_2", "image_3"):
            Image.fromarray(rng.integers(0, 255, (height, width, 3), dtype=np.uint8)).save(
                tmp_path / folder / name)
        encoded = np.round(rng.uniform(5, 20, (height, width)) * 256).astype(np.uint16)
        encoded[rng.random((height, width)) > density] = 0
        Image.fromarray(encoded).save(tmp_path / "disp_occ_0" / name)     # mode I;16
        (tmp_path / "calib_cam_to_cam" / f"{index:06d}.txt").write_text(calib)
        truths.append(torch.from_numpy(encoded.astype(np.float64) / 256.0))
    dataset = ResizedDataset(Kitti2015Dataset(tmp_path))
    report = evaluate_model(ConstantDisparity(), dataset, torch.device("cpu"), (0.5, 32.0),
                            stereo=True, progress=False)
    summary = report.summary["all"]
    predictions = [(torch.full_like(gt, ConstantDisparity.disparity), gt) for gt in truths]
    assert summary["disparity_pixels"] == sum(int((gt > 0).sum()) for gt in truths)
    epe = [float((p - gt).abs()[gt > 0].mean()) for p, gt in predictions]
    assert summary["epe"] == pytest.approx(sum(epe) / 2, rel=1e-5)
    assert summary["d1_pct"] == pytest.approx(devkit_d1(predictions), rel=1e-5)

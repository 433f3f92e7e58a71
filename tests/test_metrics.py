"""The evaluation metrics against values computed by hand."""
import math

import pytest
import torch

from data_helpers import devkit_d1
from nassd.evaluation.evaluator import score_sample
from nassd.evaluation.metrics import (AngleHistogram, MetricAggregator, depth_metrics,
                                      disparity_metrics, normal_angles, normal_metrics)

LN2, LN43 = math.log(2.0), math.log(4.0 / 3.0)


def test_depth_metrics_by_hand():
    # z* = 1, 2, 4, 1.5 and z = 2 everywhere: errors 1, 0, -2, 0.5; ratios 2, 1, 2, 4/3.
    gt = torch.tensor([1.0, 2.0, 4.0, 1.5, 3.0])
    pred = torch.tensor([2.0, 2.0, 2.0, 2.0, 0.0])      # the last pixel is masked out
    mask = torch.tensor([True, True, True, True, False])
    m = depth_metrics(pred, gt, mask)
    d = [LN2, 0.0, -LN2, LN43]
    mean_d = sum(d) / 4
    expected = {
        "abs_rel": (1 + 0 + 0.5 + 0.5 / 1.5) / 4,
        "abs_diff": (1 + 0 + 2 + 0.5) / 4,
        "abs_inv": (0.5 + 0 + 0.25 + (2 / 3 - 0.5)) / 4,
        "sq_rel": (1 + 0 + 4 / 4 + 0.25 / 1.5) / 4,
        "rmse": math.sqrt((1 + 0 + 4 + 0.25) / 4),
        "rmse_log": math.sqrt(sum(x * x for x in d) / 4),
        "sc_inv": math.sqrt(sum(x * x for x in d) / 4 - mean_d ** 2),
        "delta_1_25": 1 / 4,          # only the exact pixel
        "delta_1_25_2": 2 / 4,        # + ratio 4/3 < 1.5625
        "delta_1_25_3": 2 / 4,        # ratio 2 > 1.953
    }
    assert m.keys() == expected.keys()
    for key, value in expected.items():
        assert m[key] == pytest.approx(value, rel=1e-12), key


def test_depth_metrics_empty_mask_and_zero_prediction():
    gt = torch.tensor([1.0, 2.0])
    assert depth_metrics(gt, gt, torch.zeros(2, dtype=torch.bool)) == {}
    m = depth_metrics(torch.zeros(2), gt, torch.ones(2, dtype=torch.bool))
    assert all(math.isfinite(v) for v in m.values())


def test_depth_metrics_shape_error_names_shapes():
    with pytest.raises(ValueError, match="shapes differ"):
        depth_metrics(torch.ones(3), torch.ones(4), torch.ones(4, dtype=torch.bool))


def _rotated(degrees):
    """Unit normals at the given angles from (0, 0, -1), rotated about the x axis."""
    a = torch.deg2rad(torch.tensor(degrees, dtype=torch.float64))
    return torch.stack([torch.zeros_like(a), torch.sin(a), -torch.cos(a)])


def test_normal_metrics_by_hand():
    pred = _rotated([0.0, 0.0, 0.0, 0.0, 0.0]) * 3.0       # length does not matter
    gt = _rotated([10.0, 20.0, 45.0, 90.0, 0.0])
    gt[:, 4] = 0                                           # no ground truth here
    angles = normal_angles(pred, gt, torch.ones(5, dtype=torch.bool))
    assert angles.tolist() == pytest.approx([10.0, 20.0, 45.0, 90.0])
    m = normal_metrics(angles)
    assert m["normal_mean"] == pytest.approx(41.25)
    assert m["normal_median"] == pytest.approx(32.5)
    assert m["normal_pct_11_25"] == pytest.approx(25.0)
    assert m["normal_pct_22_5"] == pytest.approx(50.0)
    assert m["normal_pct_30"] == pytest.approx(50.0)


def test_opposite_normals_are_180_degrees_apart():
    pred = torch.tensor([[0.0, 1.0], [0.0, 0.0], [-1.0, -1.0]])
    gt = torch.tensor([[0.0, -1.0], [0.0, 0.0], [1.0, -1.0]])
    angles = normal_angles(pred, gt, torch.ones(2, dtype=torch.bool))
    assert angles.tolist() == pytest.approx([180.0, 90.0])


def test_angle_histogram_median_is_within_half_a_bin():
    # The median is read as the centre of its 0.01-degree bin, so it is off by at most 0.005.
    for angle in (10.0, 10.004, 10.009, 33.3391):
        histogram = AngleHistogram()
        histogram.add(torch.full((5,), angle))
        assert abs(histogram.summary()["normal_median"] - angle) <= AngleHistogram.BIN / 2 + 1e-9


def test_angle_histogram_pools_images():
    histogram = AngleHistogram()
    histogram.add(torch.tensor([10.0, 45.0]))
    histogram.add(torch.tensor([20.0]))
    m = histogram.summary()
    assert m["normal_mean"] == pytest.approx(25.0)
    assert m["normal_median"] == pytest.approx(20.0, abs=AngleHistogram.BIN)
    assert m["normal_pct_11_25"] == pytest.approx(100 / 3)


def test_disparity_metrics_by_hand():
    gt = torch.tensor([10.0, 10.0, 100.0, 50.0])
    pred = torch.tensor([10.5, 12.0, 104.0, 54.0])        # errors 0.5, 2, 4, 4
    m = disparity_metrics(pred, gt, torch.ones(4, dtype=torch.bool))
    assert m["epe"] == pytest.approx(2.625)
    assert m["bad1_pct"] == pytest.approx(75.0)
    assert m["bad3_pct"] == pytest.approx(50.0)
    # D1: > 3 px and > 5 %: 4 px of 100 is not (5 px), 4 px of 50 is (2.5 px).
    assert m["d1_pct"] == pytest.approx(25.0)


def test_aggregator_means_images_and_pools_angles():
    aggregator = MetricAggregator()
    aggregator.add("all", {"abs_rel": 0.1, "normal_mean": 99.0}, torch.tensor([10.0]))
    aggregator.add("all", {"abs_rel": 0.3}, torch.tensor([20.0, 30.0, 40.0]))
    summary = aggregator.summary()["all"]
    assert summary["abs_rel"] == pytest.approx(0.2)
    assert summary["normal_mean"] == pytest.approx(25.0)   # pooled over the 4 pixels
    assert summary["images"] == 2


def test_score_sample_regions_and_disparity():
    # Two pixels planar, one textureless; a stereo pair with f = 100 px and baseline 0.5 m.
    gt = torch.tensor([[[1.0, 2.0, 5.0, 0.0]]])
    pred = torch.tensor([[[1.0, 2.5, 5.0, 3.0]]])
    labels = torch.tensor([[[1, 1, 2, 1]]], dtype=torch.uint8)
    K = torch.tensor([[100.0, 0, 1.5], [0, 100.0, 0], [0, 0, 1]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = -0.5
    sample = {"depth": gt, "labels": labels, "K": K, "src_T_ref": T}
    groups = score_sample(pred, None, sample, (0.5, 10.0), stereo=True)
    assert set(groups) == {"all", "planar", "textureless"}
    assert groups["planar"][0]["abs_rel"] == pytest.approx(0.125)    # (0 + 0.25) / 2
    assert groups["textureless"][0]["abs_rel"] == 0.0
    # disparity f b / z: gt 50, 25, 10; pred 50, 20, 10 -> errors 0, 5, 0
    assert groups["all"][0]["epe"] == pytest.approx(5 / 3)
    assert groups["all"][0]["d1_pct"] == pytest.approx(100 / 3)


def test_d1_is_pooled_over_the_pixels_of_all_images_as_the_devkit_does():
    # 100 px with 50 outliers and 10,000 px with none: the devkit gives 50 / 10100 = 0.495 %,
    # a mean of per-image values 25 %.
    small_gt, large_gt = torch.full((10, 10), 20.0), torch.full((100, 100), 20.0)
    small_pred = small_gt.clone()
    small_pred.view(-1)[:50] = 30.0
    images = [(small_pred, small_gt), (large_gt.clone(), large_gt)]
    aggregator = MetricAggregator()
    for pred, gt in images:
        aggregator.add("all", disparity_metrics(pred, gt, gt > 0))
    summary = aggregator.summary()["all"]
    assert summary["d1_pct"] == pytest.approx(devkit_d1(images), rel=1e-12)
    assert summary["d1_pct"] == pytest.approx(100 * 50 / 10100, rel=1e-12)
    assert summary["disparity_pixels"] == 10100 and summary["images"] == 2
    assert summary["epe"] == pytest.approx((50 * 10 / 100 + 0) / 2)      # EPE: per-image mean


def test_disparity_is_scored_at_every_valid_pixel_whatever_its_depth():
    # f b = 50: ground truth at 0.1 m (disparity 500) and 200 m (0.25 px) lies outside the
    # sweep range [0.5, 10] but is valid stereo ground truth; 0 and NaN are not.
    gt = torch.tensor([[[0.1, 200.0, 2.0, 0.0, float("nan")]]])
    pred = torch.tensor([[[0.125, 100.0, 2.0, 1.0, 1.0]]])
    K = torch.tensor([[100.0, 0, 2.0], [0, 100.0, 0], [0, 0, 1]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = -0.5
    values, _ = score_sample(pred, None, {"depth": gt, "K": K, "src_T_ref": T}, (0.5, 10.0),
                             stereo=True)["all"]
    # disparities: gt 500, 0.25, 25; pred 400, 0.5, 25 -> errors 100, 0.25, 0
    assert values["epe"] == pytest.approx((100 + 0.25 + 0) / 3)
    assert values["disparity_pixels"] == 3
    assert values["d1_pct"] == pytest.approx(100 / 3)
    assert values["abs_rel"] == 0.0                  # depth: only the in-range pixel (2 m)


def test_max_depth_scores_dpsnets_protocol():
    from nassd.cli import build_parser
    from nassd.evaluation.evaluator import depth_protocol

    parse = lambda *a: build_parser().parse_args(["evaluate", "--checkpoint", "c.pt", *a])
    assert parse().max_depth is None and parse("--max-depth").max_depth == 10.0
    assert parse("--max-depth", "4").max_depth == 4.0
    assert depth_protocol(0.5, 64) == (0.5, 32.0)                  # the sweep range
    assert depth_protocol(0.5, 64, 10.0) == (0.5, 10.0)            # DPSNet: mindepth..max depth
    with pytest.raises(ValueError, match="--max-depth"):
        depth_protocol(0.5, 64, 0.4)
    gt = torch.tensor([[[1.0, 8.0, 20.0]]])
    pred = torch.tensor([[[1.0, 4.0, 10.0]]])
    sample = {"depth": gt}
    dpsnet = score_sample(pred, None, sample, depth_protocol(0.5, 64, 10.0))["all"][0]
    sweep = score_sample(pred, None, sample, depth_protocol(0.5, 64))["all"][0]
    assert dpsnet["abs_rel"] == pytest.approx(0.25)          # (0 + 0.5) / 2: 20 m left out
    assert sweep["abs_rel"] == pytest.approx(1 / 3)          # (0 + 0.5 + 0.5) / 3

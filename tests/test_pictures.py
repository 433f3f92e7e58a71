"""Figures: every kind renders headless and is written at a size that does not depend on the
input's; colour bars span the range asked for; masked pixels are a colour on no map."""
import types

import matplotlib
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from nassd.data.datasets import ResizedDataset, build_dataset, describe_sample
from nassd.data.synthetic.dataset import write_synthetic_dataset
from nassd.pictures.figures import (DEPTH_CMAP, DPI, ERROR_CMAP, MASKED, PROBABILITY_CMAP,
                                    depth_panel, error_panel, map_figure,
                                    normal_colors, normal_legend, normal_panel, prediction_figure,
                                    probability_panel, save_figure, summary_figure)
from nassd.pictures.figure_options import figure_caption
from nassd.pictures.inside import (SLICE_COLUMNS, distributions_figure, nnet_slices_figure,
                                   offsets_figure, probability_row_figure)

MINDEPTH, PLANES = 0.5, 16


def prediction(seed: int, height: int, width: int):
    """A sample (GT depth with a hole, normals) and a model-like output of that size."""
    g = torch.Generator().manual_seed(seed)
    depth = 1.0 + 5.0 * torch.rand(1, height, width, generator=g)
    depth[:, : height // 4, : width // 4] = 0  # no ground truth there
    towards_camera = torch.tensor([0, 0, 2.0])[:, None, None]
    normal = F.normalize(torch.randn(3, height, width, generator=g) - towards_camera, dim=0)
    sample = {"ref_image": torch.rand(3, height, width, generator=g), "depth": depth,
              "normal": normal}
    output = types.SimpleNamespace(final_depth=depth[None] * 1.1 + 0.2,
                                   final_normal=F.normalize(normal + 0.1, dim=0)[None])
    return sample, output


def probabilities(seed: int, height: int, width: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(3 * torch.randn(PLANES, height, width, generator=g), 0)


def build(kind: str, seed: int, height: int, width: int):
    sample, output = prediction(seed, height, width)
    p = probabilities(seed, height, width)
    valid = sample["depth"][0] > 0
    if kind == "prediction":
        return prediction_figure(sample, output)
    if kind == "summary":
        before = types.SimpleNamespace(final_depth=torch.full_like(output.final_depth, 3.0),
                                       final_normal=None)
        return summary_figure(sample, before, output, {
            "untrained": {"abs_rel": 0.6, "rmse": 1.5}, "trained": {"abs_rel": 0.2, "rmse": 0.4,
                                                                  "normal_mean": 21.0}})
    if kind == "depth":
        return map_figure(depth_panel, sample["depth"], (1.0, 6.0), valid)
    if kind == "confidence":
        return map_figure(probability_panel, p.amax(0), "confidence")
    if kind == "normal":
        return map_figure(normal_panel, sample["normal"], valid)
    if kind == "offsets":
        return offsets_figure(list(p[:5]), range(-2, 3), valid, 0.5)
    if kind == "probability_row":
        planes = torch.rand(width, generator=torch.Generator().manual_seed(seed)) * PLANES
        planes[::3] = torch.nan
        return probability_row_figure(p[:, height // 2], height // 2, planes, planes + 1, MINDEPTH)
    if kind == "distributions":
        pixels = [(0, 0), (width - 1, height - 1), (1, 2)]
        return distributions_figure([p[:, v, u] for u, v in pixels], pixels, [2.0, None, 4.5],
                                    [2.2, 1.0, 3.0], MINDEPTH)
    if kind == "nnet_slices":
        slices = torch.randn(2, 3, height, width)
        share = torch.softmax(torch.randn(2, height, width), 0)
        return nnet_slices_figure(F.normalize(slices, dim=1), share, PLANES, MINDEPTH)
    raise AssertionError(kind)


KINDS = ("prediction", "summary", "depth", "confidence", "normal", "offsets", "probability_row",
         "distributions", "nnet_slices")


@pytest.mark.parametrize("kind", KINDS)
def test_every_figure_is_written_at_a_readable_size(kind, tmp_path, fresh_seed):
    sizes = []
    for height, width in ((6, 10), (42, 70)):  # one aspect, tiny and larger inputs
        fig = build(kind, fresh_seed, height, width)
        path = save_figure(fig, tmp_path / f"{kind}_{width}")
        assert path.suffix == ".png" and path.stat().st_size > 1000
        with Image.open(path) as image:
            assert image.size == tuple(round(v * DPI) for v in fig.get_size_inches())
            sizes.append(image.size)
        for ax in fig.axes:  # the map panels (colour bars and legends are insets)
            if ax.images:
                assert ax.get_window_extent().width >= 200, (kind, ax.get_title())
    assert sizes[0] == sizes[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{kind}_10.png", f"{kind}_70.png"]


def colour_bar(fig, title: str):
    """The colour bar of the panel titled ``title``."""
    (ax,) = [ax for ax in fig.axes if ax.get_title() == title]
    return ax.images[0].colorbar


def assert_bar_range(bar, low: float, high: float):
    assert (bar.norm.vmin, bar.norm.vmax) == pytest.approx((low, high), rel=1e-12)
    assert sorted(bar.ax.get_ylim()) == pytest.approx([low, high], rel=1e-6)


def test_colour_bars_span_the_range_asked_for(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    low = float(rng.uniform(0.3, 2.0))
    high = low + float(rng.uniform(0.1, 20.0))
    depth = rng.uniform(0.1, 30.0, (7, 11))
    fig = map_figure(depth_panel, depth, (low, high), title="d")
    fig.canvas.draw()
    assert_bar_range(colour_bar(fig, "d"), low, high)

    vmax = float(rng.uniform(0.05, 2.0))
    fig = map_figure(error_panel, depth, vmax, relative=False, title="e")
    fig.canvas.draw()
    assert_bar_range(colour_bar(fig, "e"), 0.0, vmax)
    label = colour_bar(fig, "e").ax.get_ylabel()
    assert "absolute" in label and "(m)" in label and ERROR_CMAP in label

    fig = map_figure(probability_panel, rng.uniform(0, 1, (5, 9)), "p")
    fig.canvas.draw()
    assert_bar_range(colour_bar(fig, "p"), 0.0, 1.0)

    # viz: the offset maps share the scale asked for; a row's scale ends at its largest value.
    p = probabilities(fresh_seed, 6, 9)
    fig = offsets_figure(list(p[:5]), range(-2, 3), None, 0.4)
    fig.canvas.draw()
    assert_bar_range(colour_bar(fig, "p at GT plane +0"), 0.0, 0.4)
    fig = probability_row_figure(p[:, 3], 3, torch.full((9,), torch.nan), torch.ones(9), MINDEPTH)
    fig.canvas.draw()
    assert_bar_range(colour_bar(fig, "plane probability along row v = 3"), 0.0,
                     float(p[:, 3].max()))

    # The prediction figure's depth maps share the ground truth's range over its valid pixels.
    sample, output = prediction(fresh_seed, 9, 13)
    gt = sample["depth"][sample["depth"] > 0]
    fig = prediction_figure(sample, output)
    fig.canvas.draw()
    for title in ("ground-truth depth", "predicted depth"):
        bar = colour_bar(fig, title)
        assert_bar_range(bar, float(gt.min()), float(gt.max()))
        assert "depth (m)" in bar.ax.get_ylabel() and DEPTH_CMAP in bar.ax.get_ylabel()
    assert_bar_range(colour_bar(fig, "depth error"), 0.0, 0.3)


def test_masked_pixels_are_drawn_in_a_colour_on_no_map(tmp_path, fresh_seed):
    for name in (DEPTH_CMAP, ERROR_CMAP, PROBABILITY_CMAP):
        colours = matplotlib.colormaps[name](np.linspace(0, 1, 1024))[:, :3]
        assert np.linalg.norm(colours - MASKED, axis=1).min() > 0.15, name
    # A unit normal's colour c has |2c - 1| = 1.
    assert abs(np.linalg.norm(2 * np.array(MASKED) - 1) - 1) > 0.1

    depth = np.random.default_rng(fresh_seed).uniform(1.0, 5.0, (10, 20))
    mask = np.ones_like(depth)
    counts = []
    for hole in (False, True):
        if hole:
            mask[:5, :10] = 0  # a quarter of the map
        fig = map_figure(depth_panel, depth, (1.0, 5.0), mask, title="d")
        with Image.open(save_figure(fig, tmp_path / f"m{hole}")) as image:
            rgb = np.asarray(image.convert("RGB")).astype(int)
        counts.append(int((np.abs(rgb - np.round(np.array(MASKED) * 255)).max(-1) <= 1).sum()))
        box = [ax for ax in fig.axes if ax.get_title() == "d"][0].get_window_extent()
    assert counts[1] - counts[0] >= 0.9 * box.width * box.height / 4


def test_normal_colours_and_their_legend():
    facing = np.array([0.0, 0.0, -1.0])[:, None]
    right = np.array([1.0, 0.0, 0.0])[:, None]
    np.testing.assert_allclose(normal_colors(facing)[0], [0.5, 0.5, 1.0])
    np.testing.assert_allclose(normal_colors(right)[0], [1.0, 0.5, 0.5])
    fig = map_figure(normal_panel, np.tile(facing[:, :, None], (1, 4, 6)), title="n")
    legend = [ax for ax in fig.axes[0].child_axes if ax.get_title().startswith("normal colours")]
    assert len(legend) == 1
    sphere = legend[0].images[0].get_array()
    size = sphere.shape[0]
    np.testing.assert_allclose(sphere[size // 2, size // 2, :3], [0.5, 0.5, 1.0])  # centre
    np.testing.assert_allclose(sphere[size // 2, -1, :3], [1.0, 0.5, 0.5], atol=1e-6)  # +x edge
    assert sphere[0, 0, 3] == 0  # outside the sphere: transparent
    normal_legend(fig.add_subplot())  # draws on any axes


@pytest.mark.parametrize("fmt, magic", [("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_vector_formats_for_papers(fmt, magic, tmp_path):
    sample, output = prediction(0, 8, 12)
    path = save_figure(prediction_figure(sample, output), tmp_path / "p.png", fmt)
    assert path.name == f"p.{fmt}" and path.read_bytes().startswith(magic)
    dotted = save_figure(prediction_figure(sample, output), tmp_path / "demon:v1.2_000", fmt)
    assert dotted.name == f"demon:v1.2_000.{fmt}"


def test_unknown_format_is_refused(tmp_path):
    with pytest.raises(ValueError, match="figure format 'jpg'"):
        save_figure(map_figure(probability_panel, np.zeros((4, 4)), "p"), tmp_path / "p", "jpg")


def tick_labels(fig) -> list[list]:
    """The drawn tick labels of every axis of ``fig`` (secondary axes included), one list an
    axis."""
    fig.canvas.draw()
    axes = [a for ax in fig.axes for a in (ax, *ax.child_axes)]
    return [[t for t in labels if t.get_text() and t.get_visible()]
            for ax in axes for labels in (ax.get_xticklabels(), ax.get_yticklabels())]


@pytest.mark.parametrize("planes", [16, 32, 64])
def test_plane_depth_tick_labels_never_overlap(planes, fresh_seed):
    # Plane 0 (inf) and plane 1 lie 1/D of the axis apart: labelled both, they collided.
    g = torch.Generator().manual_seed(fresh_seed)
    p = torch.softmax(3 * torch.randn(planes, 6, 40, generator=g), 0)
    figures = [distributions_figure([p[:, 0, 0], p[:, 3, 5]], [(0, 0), (5, 3)], [2.0, None],
                                    [2.2, 1.0], MINDEPTH),
               probability_row_figure(p[:, 3], 3, torch.full((40,), torch.nan),
                                      torch.ones(40), MINDEPTH)]
    for fig, depth_axes in zip(figures, (2, 1)):       # two pixels' x axes; the row's right axis
        axes = tick_labels(fig)
        assert sum(labels[0].get_text() == "inf" for labels in axes if labels) == depth_axes
        for labels in axes:
            boxes = [t.get_window_extent() for t in labels]
            for i, box in enumerate(boxes):
                for other in boxes[i + 1:]:
                    assert not box.overlaps(other), [t.get_text() for t in labels]


@pytest.mark.parametrize("slices", [2, 5, 8])
def test_nnet_slices_wrap_into_rows(slices, fresh_seed):
    g = torch.Generator().manual_seed(fresh_seed)
    directions = F.normalize(torch.randn(slices, 3, 6, 8, generator=g), dim=1)
    shares = torch.softmax(torch.randn(slices, 6, 8, generator=g), 0)
    fig = nnet_slices_figure(directions, shares, 8 * slices, MINDEPTH)
    fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.images and ax.get_title()]
    assert len(panels) == 2 * slices
    columns = {round(ax.get_position().x0, 3) for ax in panels}
    rows = {round(ax.get_position().y0, 3) for ax in panels}
    assert len(columns) == min(slices, SLICE_COLUMNS)
    assert len(rows) == 2 * -(-slices // SLICE_COLUMNS)
    assert fig.get_size_inches()[0] * DPI <= 1600
    titles = [ax.get_title() for ax in panels]
    assert titles.count(f"slice {slices - 1}: share") == 1


def test_figures_name_their_model_and_sample(tmp_path):
    caption = figure_caption(tmp_path / "run" / "best.pt", 2000, "scene_00003, frame 0001")
    assert caption == "model best.pt (step 2000) | sample scene_00003, frame 0001"
    assert figure_caption() is None and figure_caption(sample="a") == "sample a"
    sample, output = prediction(0, 8, 12)
    assert prediction_figure(sample, output, caption=caption).get_suptitle() == caption
    assert prediction_figure(sample, output).get_suptitle() == ""
    assert summary_figure(sample, output, output, {"trained": {"abs_rel": 0.2}},
                          caption).get_suptitle() == caption
    write_synthetic_dataset(tmp_path / "data", num_scenes=2, views_per_scene=2, height=8,
                            width=12, seed=0, test_fraction=0.5)
    dataset = ResizedDataset(build_dataset("synthetic", tmp_path / "data", "test", 1), (8, 12))
    scene = (tmp_path / "data" / "test.txt").read_text().split()[0]
    assert [describe_sample(dataset, i) for i in range(len(dataset))] == [
        f"{scene}, frame 0000", f"{scene}, frame 0001"]
    assert describe_sample(torch.utils.data.TensorDataset(torch.zeros(2)), 0) is None


def test_missing_ground_truth_normals_are_said_not_left_blank():
    sample, output = prediction(0, 8, 12)
    for normal in (None, torch.zeros(3, 8, 12)):      # no normals, or a "no normal" map
        shown = {**sample, "normal": normal} if normal is not None else {
            k: v for k, v in sample.items() if k != "normal"}
        for fig, text in ((prediction_figure(shown, output), "no GT normals"),
                          (summary_figure(shown, output, output, {"trained": {"rmse": 1.0}}),
                           "no ground-truth normals")):
            said = [t.get_text() for ax in fig.axes for t in ax.texts]
            assert any(t.startswith(text) for t in said), said
            assert not any(ax.get_title() in ("GT normals", "ground-truth normals")
                           for ax in fig.axes)


def test_depth_colour_bar_names_its_unit():
    depth = np.linspace(1.0, 3.0, 12).reshape(3, 4)
    for unit in ("m", "SfM units"):
        fig = map_figure(depth_panel, depth, (1.0, 3.0), title="d", unit=unit)
        label = colour_bar(fig, "d").ax.get_ylabel()
        assert label.startswith(f"depth ({unit}), inverse-depth scale")

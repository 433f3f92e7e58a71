"""Plots of training logs, training benchmarks and studies: drawn from the files' values."""
import numpy as np
import pytest
from PIL import Image

from nassd.runtime.logging_utils import CsvLog
from nassd.pictures.figures import DPI, save_figure
from nassd.pictures.plots import memory_vs_resolution, metric_over_steps, study_bars


def assert_written(fig, path):
    path = save_figure(fig, path)
    with Image.open(path) as image:
        assert image.size == tuple(round(v * DPI) for v in fig.get_size_inches())
    assert path.stat().st_size > 1000


def test_metric_over_steps_plots_the_log(tmp_path, fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    logs = {}
    for run in ("a", "b"):
        (tmp_path / run).mkdir()
        log = CsvLog(tmp_path / run / "val_log.csv")
        values = rng.uniform(0.1, 1.0, 4)
        for step, value in zip((5, 10, 15, 20), values):
            log.write({"step": step, "abs_rel": value, "rmse": 1.0})
        logs[run] = (log.path, values)
    fig = metric_over_steps({run: path for run, (path, _) in logs.items()})
    lines = fig.axes[0].get_lines()
    assert [line.get_label() for line in lines] == ["a", "b"]
    for line, (_, values) in zip(lines, logs.values()):
        np.testing.assert_allclose(line.get_ydata(), values)
        np.testing.assert_allclose(line.get_xdata(), [5, 10, 15, 20])
    assert fig.axes[0].get_ylabel() == "Abs Rel"
    assert_written(fig, tmp_path / "steps")
    with pytest.raises(ValueError, match="no column 'sq_rel'.*abs_rel"):
        metric_over_steps({"a": logs["a"][0]}, "sq_rel")


def test_memory_vs_resolution_marks_the_rows_that_did_not_run(tmp_path, fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    rows = []
    for setting in ("authors", "efficient"):
        for size, batch in (("320x240", 3), ("640x480", 1), ("1920x1080", 4)):
            failed = setting == "authors" and size == "1920x1080"
            rows.append({"setting": setting, "size": size, "batch": batch, "dtype": "fp32",
                         "step_ms": None if failed else float(rng.uniform(100, 900)),
                         "peak_mb": None if failed else float(rng.uniform(500, 9000)),
                         "status": "oom" if failed else "ok"})
    fig = memory_vs_resolution({"facts": {"card": "Test Card"}, "rows": rows})
    memory_ax = fig.axes[0]
    assert "Test Card" in memory_ax.get_title()
    authors, crosses, efficient = memory_ax.get_lines()
    np.testing.assert_allclose(authors.get_xdata(), [0.2304, 0.3072])  # megapixels per step
    np.testing.assert_allclose(authors.get_ydata(), [r["peak_mb"] / 1e3 for r in rows[:2]])
    np.testing.assert_allclose(efficient.get_ydata(), [r["peak_mb"] / 1e3 for r in rows[3:]])
    np.testing.assert_allclose(crosses.get_xdata(), [4 * 1920 * 1080 / 1e6])
    assert crosses.get_label() == "authors fp32: oom"
    np.testing.assert_allclose(fig.axes[1].get_lines()[0].get_ydata(),
                               [r["step_ms"] for r in rows[:2]])
    assert_written(fig, tmp_path / "memory")
    with pytest.raises(ValueError, match="no rows"):
        memory_vs_resolution({"rows": []})


def test_study_bars_one_bar_per_run_and_region(tmp_path):
    reports = {run: {"results": {"synthetic": {
        "all": {"abs_rel": 0.1 * i}, "planar": {"abs_rel": 0.1 * i + 0.01}}}}
        for i, run in enumerate(("a_seed0", "b_seed0", "c_seed0"), 1)}
    fig = study_bars(reports)
    ax = fig.axes[0]
    heights = [bar.get_height() for bar in ax.patches]
    np.testing.assert_allclose(heights, [0.1, 0.2, 0.3, 0.11, 0.21, 0.31])
    assert [t.get_text() for t in ax.get_xticklabels()] == list(reports)
    assert_written(fig, tmp_path / "study")
    with pytest.raises(ValueError, match="demon"):
        study_bars(reports, dataset="demon")

"""bench/bench_cpu_train.py runs its default layouts and writes its rows (at a tiny size)."""
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "bench"))
import bench_cpu_train  # noqa: E402


def test_every_layout_is_timed_and_written(tmp_path):
    out = tmp_path / "cpu-train.json"
    rows = bench_cpu_train.main(["--sizes", "32x32:1", "--views", "1", "--warmup", "0",
                                 "--iters", "1", "--json", str(out)])
    assert len(rows) == 1 and rows[0]["size"] == "32x32"
    assert all(rows[0][f"{layout}_ms"] > 0 for layout in bench_cpu_train.DEFAULT_LAYOUTS)
    assert rows[0]["ratio"] == rows[0]["contiguous_ms"] / rows[0]["channels_last_3d_ms"]
    assert "channels_last_ms" not in rows[0] and "ratio_2d" not in rows[0]
    saved = json.loads(out.read_text())
    assert saved["rows"] == rows and "command" in saved["facts"]

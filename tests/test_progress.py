"""The training bar of a time-budgeted run counts seconds of the budget, not unreachable steps."""
import io

from nassd.runtime.progress import TrainProgress


def test_budgeted_bar_shows_elapsed_of_budget_steps_and_rate(monkeypatch):
    clock = iter([100.0, 103.0, 106.0])
    monkeypatch.setattr("nassd.runtime.progress.time.perf_counter", lambda: next(clock))
    out = io.StringIO()
    bar = TrainProgress(100000, 10, 180.0, enabled=True, file=out)
    bar.update(16, loss="0.5")
    bar.update(22, loss="0.4")
    bar.bar.refresh()
    bar.close()
    last = out.getvalue().split("\r")[-1]
    assert "6/180 s" in last and "step=22 (max 100000)" in last and "steps/s=2.00" in last
    assert "/100000" not in last and "loss=0.4" in last


def test_unbudgeted_bar_counts_steps():
    out = io.StringIO()
    bar = TrainProgress(50, 0, None, enabled=True, file=out)
    bar.update(5, loss="1.0")
    bar.bar.refresh()
    bar.close()
    assert "5/50" in out.getvalue().split("\r")[-1]

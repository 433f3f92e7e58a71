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


def test_the_bar_names_the_first_step_and_its_rate_counts_the_steps_after_it(monkeypatch):
    # A first step of 400 s, then steps of 2 s: the rate is 0.5 step/s, not 4/406.
    now = [0.0]
    monkeypatch.setattr("nassd.runtime.progress.time.perf_counter", lambda: now[0])
    monkeypatch.setattr("tqdm.std.time", lambda: now[0])
    out = io.StringIO()
    bar = TrainProgress(100, 0, None, enabled=True, file=out)
    assert "train (first step)" in out.getvalue()
    for step, seconds in ((1, 400.0), (2, 2.0), (3, 2.0), (4, 2.0)):
        now[0] += seconds
        bar.update(step, loss="1.0")
    bar.bar.refresh()
    bar.close()
    last = out.getvalue().split("\r")[-1]
    assert last.startswith("train:") and "4/100" in last and "first step=400 s" in last
    assert "0.50step/s" in last or "2.00s/step" in last, last

"""The CSV training log on resume: rows after the checkpoint dropped, an empty file survived."""
import pytest

from nassd.runtime.logging_utils import CsvLog, read_csv_log


def test_resume_drops_later_rows_and_starts_an_empty_log_afresh(tmp_path):
    path = tmp_path / "train_log.csv"
    log = CsvLog(path)
    for step in (1, 2, 3):
        log.write({"step": step, "total": 0.5 * step})
    CsvLog(path, resume_step=2).write({"step": 3, "total": 9.0})
    assert read_csv_log(path) == [{"step": 1, "total": 0.5}, {"step": 2, "total": 1.0},
                                  {"step": 3, "total": 9.0}]
    path.write_bytes(b"")   # as a kill during an in-place rewrite used to leave it
    with pytest.warns(UserWarning, match="train_log.csv has no header row"):
        resumed = CsvLog(path, resume_step=3)
    resumed.write({"step": 4, "total": 2.0})
    assert read_csv_log(path) == [{"step": 4, "total": 2.0}]

"""Progress lines: done/total, rate, ETA; a wall-clock budget's time left and work rate."""
import io

import pytest

from quickseg_ros.progress import BudgetProgress, Progress, format_duration


def test_format_duration():
    assert (format_duration(5), format_duration(75), format_duration(3720)) == ("5s", "1m15s", "1h02m")


def test_progress_line_has_rate_and_eta(monkeypatch):
    clock = iter([100.0, 110.0, 110.0])
    monkeypatch.setattr("quickseg_ros.progress.time.monotonic", lambda: next(clock))
    stream = io.StringIO()
    progress = Progress("replay", 200, "frames", stream=stream)
    progress.update(50, extra="cam0")
    assert stream.getvalue().strip() == "[replay]  50/200 frames (25%)  5.0 frames/s  ETA 30s  elapsed 10s  cam0"


def test_time_budget_progress_omits_the_rate(monkeypatch):
    clock = iter([0.0, 60.0, 60.0])
    monkeypatch.setattr("quickseg_ros.progress.time.monotonic", lambda: next(clock))
    stream = io.StringIO()
    Progress("train", 240, "s", stream=stream, show_rate=False).update(60, extra="loss 0.5")
    assert stream.getvalue().strip() == "[train]  60/240 s (25%)  ETA 3m00s  loss 0.5"


def test_budget_progress_reads_its_own_clock_so_the_first_line_after_a_step_is_sane(monkeypatch):
    # start, then one 2 s step: the line is printed at the clock's reading after it
    clock = iter([1000.0, 1002.0, 1002.0, 1030.0])
    monkeypatch.setattr("quickseg_ros.progress.time.monotonic", lambda: next(clock))
    stream = io.StringIO()
    progress = BudgetProgress("train tutor", 3000, "images", interval_s=15, stream=stream)
    assert progress.elapsed() == 2.0
    progress.update(8, extra="step 1")
    assert stream.getvalue().strip() == "[train tutor]  2s of 50m00s (0%)  ETA 49m58s  8 images  4.0 images/s  step 1"
    progress.update(120)  # 28 s later, beyond the 15 s interval
    assert stream.getvalue().splitlines()[-1] == ("[train tutor]  30s of 50m00s (1%)  ETA 49m30s  120 images  "
                                                  "4.0 images/s")


def test_budget_progress_never_counts_past_its_budget_nor_prints_between_intervals(monkeypatch):
    clock = iter([0.0, 5.0, 9.0, 70.0])
    monkeypatch.setattr("quickseg_ros.progress.time.monotonic", lambda: next(clock))
    stream = io.StringIO()
    progress = BudgetProgress("pretraining", 60, "images", interval_s=10, stream=stream)
    progress.update(10)
    progress.update(20)  # 4 s after the first line: not printed
    progress.update(140, force=True)  # the last step ended 10 s past the budget
    lines = stream.getvalue().splitlines()
    assert lines == ["[pretraining]  5s of 1m00s (8%)  ETA 55s  10 images  2.0 images/s",
                     "[pretraining]  1m00s of 1m00s (100%)  ETA 0s  140 images  2.0 images/s"]


@pytest.mark.parametrize("budget", [0, -5, float("nan")])
def test_budget_progress_refuses_a_budget_that_is_not_positive(budget):
    with pytest.raises(ValueError, match="a time budget must be positive"):
        BudgetProgress("train", budget)

"""Progress lines: done/total, rate, ETA."""
import io

from quickseg_ros.progress import Progress, format_duration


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

"""The tutor benchmark's bookkeeping: rows kept from an earlier run keep the date they were measured."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import tutor_table3  # noqa: E402


def test_a_row_kept_for_the_first_time_names_the_run_it_comes_from():
    assert tutor_table3.kept_budget("same", "2026-12-17") == "same, kept from 2026-12-17"
    assert tutor_table3.kept_budget("same", None) == "same, kept from the run before"


def test_a_row_kept_twice_keeps_the_date_it_was_measured():
    # the second run used to append the first keeping run's date beside the measurement's own
    once = tutor_table3.kept_budget("same", "2026-12-17")
    assert tutor_table3.kept_budget(once, "2026-12-21") == "same, kept from 2026-12-17"

"""The child benchmark refuses bad arguments with the reason before any teaching or training."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import child_learning  # noqa: E402


def refused(argv, capsys) -> str:
    with pytest.raises(SystemExit) as stop:
        child_learning.main(argv)
    assert stop.value.code == 2
    return capsys.readouterr().err


def test_a_missing_start_checkpoint_is_refused(tmp_path, capsys):
    assert "no such checkpoint" in refused(["--start", str(tmp_path / "nothing.pt")], capsys)


def test_a_corrupt_start_checkpoint_is_refused_with_the_reason(tmp_path, capsys):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    message = refused(["--start", str(corrupt)], capsys)
    assert f"--start {corrupt}:" in message and "checkpoint" in message.split(":", 2)[-1]


@pytest.mark.parametrize("variant,reason", [("no_such_field=1", "FIELD one of ClutterConfig's or ChildConfig's"),
                                            ("scale_range", "FIELD one of ClutterConfig's or ChildConfig's"),
                                            ("scale_range=[2.0, 1.0]", "scale_range must be"),
                                            ("hard_pixel_fraction=0", "hard_pixel_fraction must be in (0, 1]")])
def test_a_bad_variant_is_refused_with_the_reason(variant, reason, capsys):
    message = refused(["--variant", variant], capsys)
    assert "--variant" in message and reason in message


def test_item_errors_reads_each_items_row_and_its_worst_confusion():
    confusion = child_learning.Confusion(4)
    # truth row by row: background 0, items 1..3 (class 3 never present in the scenes)
    confusion.matrix[:] = [[90, 4, 6, 0],
                           [10, 30, 60, 0],
                           [0, 5, 95, 0],
                           [0, 0, 0, 0]]
    errors = child_learning.item_errors(confusion, [1, 2], {1: "book", 2: "tape", 3: "cup"})
    assert set(errors) == {"book", "tape"}
    book, tape = errors["book"], errors["tape"]
    assert (book["recall"], book["as_background"], book["as_other"], book["other"]) == (30.0, 10.0, 60.0, "tape")
    assert book["background_as_it"] == 0.04 and book["iou"] == 100.0 * 30 / (100 + 39 - 30)
    assert (tape["recall"], tape["as_background"], tape["as_other"], tape["other"]) == (95.0, 0.0, 5.0, "book")
    assert tape["background_as_it"] == 0.06

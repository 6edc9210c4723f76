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

"""The README's main job, end to end on a short budget: the sample recording replayed through
five driver processes, every item taught through TeachItem as its turn comes, the graph
learning online, DetectInstances on the shipped tote scenes scored against exact masks, and
the report folder."""
import json
import re
import subprocess
import sys
from pathlib import Path

ITEMS = ["composition_book", "crayons", "duct_tape", "epsom_salts", "expo_eraser", "laugh_out_loud_jokes",
         "tennis_ball_container", "windex"]


def test_main_job_teaches_learns_detects_and_writes_the_report(tmp_path):
    demo = Path(sys.executable).parent / "quickseg_demo"
    report = tmp_path / "report"
    small = [f"{node}:{name}:={value}" for node in ("child_trainer", "clutter_generator")
             for name, value in (("width", 160), ("height", 120))]
    command = [str(demo), "--minutes", "3", "--speed", "10", "--scenes", "4", "--report", str(report)]
    for override in small:
        command += ["-p", override]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output + (report / "graph.log").read_text()
    metrics = json.loads((report / "metrics.json").read_text())
    assert list(metrics["taught"]) == ITEMS
    assert metrics["frames_received"] == 8 * 60, metrics["frames_received"]  # by the main job itself
    for label, taught in metrics["taught"].items():  # 5 cameras x 12 steps shown, most labelled and kept
        # every view reached the tutor and has one outcome, counted: no frame lost on the way or
        # ignored because teaching moved on before the tutor had it
        assert taught["frames_shown"] == 60 and taught["frames_received"] == 60, (label, taught)
        assert taught["frames_stored"] + taught["frames_rejected"] + taught["frames_dropped"] == 60, (label, taught)
        assert taught["frames_stored"] == taught["images_stored"] >= 30, (label, taught)
        assert 0 <= taught["frames_dropped"] <= 60, (label, taught)  # the tutor's queue overflowing, counted
        assert metrics["tutor_mask_iou"][label] > 30, (label, metrics["tutor_mask_iou"])
    assert all(code in (0, -2) for code in metrics["exit_codes"].values()), metrics["exit_codes"]
    detection = metrics["detection"]
    assert detection["failed_requests"] == [] and detection["scenes"] == 4
    assert set(detection["per_item_iou"]) <= set(ITEMS) and len(detection["per_item_iou"]) >= 6
    assert detection["miou"] > 5.0, detection  # chance (8 items on a tote) is well below this
    assert metrics["trainer"]["images_seen"] > 500 and metrics["trainer"]["model_version"] >= 2
    assert sorted(p.name for p in report.glob("detections_*.png")) == [f"detections_{k:02d}.png" for k in range(4)]
    assert len(list(report.glob("tutor_*.png"))) == 8 and (report / "training_curve.png").stat().st_size > 10_000
    rows = re.findall(r"^(\w+)\s+(known|novel)\s+60\s+60(\s+\d+){3}\s+([\d.]+)\s+([\d.]+|nan)$", output,
                      re.MULTILINE)
    assert [r[0] for r in rows] == ITEMS, output
    assert "[teach]" in output and "[train]" in output and "ETA" in output
    assert f"report: {report}" in output

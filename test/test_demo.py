"""The README's main job, end to end: five driver processes replay the sample recording, the
demo receives the frames and the shipped tutor labels them into a report."""
import re
import subprocess
import sys
from pathlib import Path


def test_main_job_replays_the_recording_and_writes_the_tutor_report(tmp_path):
    demo = Path(sys.executable).parent / "quickseg_demo"
    result = subprocess.run([str(demo), "--speed", "10", "--report", str(tmp_path / "report")],
                            capture_output=True, text=True, timeout=240)
    output = result.stdout + result.stderr
    received = [int(m) for m in re.findall(r"^/cam\d/image_raw\s+(\d+)\s+96", output, re.MULTILINE)]
    assert len(received) == 5, output
    # sensor-data QoS is best effort: a loaded machine may drop a frame, never most of them
    assert sum(received) >= 0.95 * 480, output
    assert result.returncode == (0 if sum(received) == 480 else 1), output
    pngs = sorted(p.name for p in (tmp_path / "report").glob("tutor_*.png"))
    assert len(pngs) == 8 and pngs[0] == "tutor_00_composition_book.png"
    rows = re.findall(r"^(\w+)\s+(known|novel)\s+([\d.]+)\s+(\d)/5$", output, re.MULTILINE)
    assert len(rows) == 8, output
    assert all(float(iou) > 30 for _, _, iou, _ in rows), rows

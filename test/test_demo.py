"""The README's main job, end to end on a short budget: the sample recording replayed through
five driver processes, every item taught through TeachItem as its turn comes, the graph
learning online, DetectInstances on the shipped tote scenes scored against exact masks, and
the report folder."""
import json
import re
import subprocess
import sys
from pathlib import Path

from conftest import wait_until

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
    picks = detection["picks"]  # every item of the 4 scenes asked for, its best instance's pick point scored
    assert set(picks) == {"on the item", "on another item", "on the tote", "nothing found"}
    # the first 4 shipped scenes show 8, 8, 8 and 4 items with at least 80 pixels: each is asked for once
    assert sum(picks.values()) == 28 and picks["on the item"] > 0, picks
    assert "pick points, each item in a scene asked for (28): " in output
    assert metrics["trainer"]["images_seen"] > 500 and metrics["trainer"]["model_version"] >= 2
    assert sorted(p.name for p in report.glob("detections_*.png")) == [f"detections_{k:02d}.png" for k in range(4)]
    assert len(list(report.glob("tutor_*.png"))) == 8 and (report / "training_curve.png").stat().st_size > 10_000
    rows = re.findall(r"^(\w+)\s+(known|novel)\s+60\s+60(\s+\d+){3}\s+([\d.]+)\s+([\d.]+|nan)$", output,
                      re.MULTILINE)
    assert [r[0] for r in rows] == ITEMS, output
    assert "[teach]" in output and "[train]" in output and "ETA" in output
    assert f"report: {report}" in output


def test_the_main_job_steps_the_platform_only_once_both_sides_of_discovery_are_matched(ros):
    # a run lost the first two steps' frames of its first item: the annotator's subscription was
    # in the graph, but the drivers' publishers had not matched it yet (best-effort frames sent
    # before that never arrive); now the drivers and the annotator say what they have matched
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from quickseg_ros.demo import Cell

    cell = ros.add(Cell(["cam0"], context=ros.context))
    annotator = ros.node("tutor_annotator")
    annotator.create_subscription(Image, "/cam0/image_raw", lambda msg: None, qos_profile_sensor_data)
    camera = ros.node("cam0_driver").create_publisher(Image, "/cam0/image_raw", qos_profile_sensor_data)
    diagnostics = ros.node("health").create_publisher(DiagnosticArray, "/diagnostics", 10)
    assert wait_until(lambda: len(cell.get_subscriptions_info_by_topic("/cam0/image_raw")) == 2
                      and camera.get_subscription_count() == 2)

    def report(annotator_publishers: int, driver_subscribers: int) -> None:
        def status(name, values):
            return DiagnosticStatus(name=name, values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        diagnostics.publish(DiagnosticArray(status=[
            status("tutor_annotator: health", {"frames pending": 0, "publishers cam0": annotator_publishers}),
            status("cam0_driver: health", {"camera": "cam0", "image subscribers": driver_subscribers})]))

    assert not cell.frames_would_arrive(["cam0"])  # nobody has said anything yet
    report(1, 1)  # the driver has matched one of the graph's two readers: perhaps not the annotator
    assert wait_until(lambda: cell.driver_health.get("cam0", {}).get("image subscribers") == "1")
    assert not cell.frames_would_arrive(["cam0"])
    report(0, 2)  # the annotator's subscription has not matched the driver yet
    assert wait_until(lambda: cell.driver_health["cam0"]["image subscribers"] == "2")
    assert not cell.frames_would_arrive(["cam0"])
    report(1, 2)
    assert wait_until(lambda: cell.frames_would_arrive(["cam0"]))

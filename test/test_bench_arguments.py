"""The child benchmark refuses bad arguments with the reason before any teaching or training."""
import sys
from pathlib import Path

import numpy as np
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


def test_a_variant_may_set_the_grids_but_not_the_scenes_size(capsys):
    # the clutter level gives the grids unless a variant names its own (a run used to stop with a
    # TypeError after the teaching); the scenes' size is the child's train_size
    assert child_learning.clutter_config((3, 4, 5), (320, 240)).grid_sizes == (3, 4, 5)
    varied = child_learning.clutter_config((3, 4, 5), (320, 240), {"grid_sizes": (4, 5, 6), "rotation_deg": 90.0})
    assert (varied.grid_sizes, varied.size, varied.rotation_deg) == ((4, 5, 6), (320, 240), 90.0)
    assert "vary train_size instead" in refused(["--variant", "size=[640, 480]"], capsys)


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


def test_the_paired_phase_needs_a_change_to_pair(capsys):
    assert "name what to pair with the defaults" in refused(["--phases", "paired"], capsys)
    assert "--paired-images" in refused(["--phases", "paired", "--variant", "rotation_deg=90",
                                         "--paired-images", "ten"], capsys)


def toy_cell():
    """Two coloured boxes taught from three views each, one test scene holding both."""
    from quickseg_ros.child_eval import InstanceScene

    rng = np.random.default_rng(0)
    taught = {}
    for k, label in enumerate(("red_box", "blue_box")):
        pairs = []
        for _ in range(3):
            image = rng.integers(0, 60, (480, 640, 3), dtype=np.uint8)
            mask = np.zeros((480, 640), np.uint8)
            x, y = rng.integers(100, 400), rng.integers(100, 250)
            mask[y:y + 120, x:x + 160] = 1
            image[mask > 0] = (200, 30, 30) if k == 0 else (30, 30, 200)
            pairs.append((image, mask))
        taught[label] = pairs
    bases = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(2)]
    scene_image, instances = bases[0].copy(), np.zeros((240, 320), np.uint16)
    scene_image[40:100, 40:120], instances[40:100, 40:120] = (200, 30, 30), 1
    scene_image[120:200, 160:260], instances[120:200, 160:260] = (30, 30, 200), 2
    scenes = {"toy": [InstanceScene(scene_image, instances, {1: "red_box", 2: "blue_box"})]}
    return taught, bases, scenes, {1: "red_box", 2: "blue_box"}


def test_a_run_marked_in_images_repeats_bit_for_bit():
    # what makes the paired phase's differences the change's alone: the same stream and seed,
    # the same images seen, the same mIoU, however fast the machine ran
    taught, bases, scenes, labels = toy_cell()

    def rows():
        out, _, _ = child_learning.run("child", 0.01, "3", [], taught, labels, bases, scenes, marks_images=[8, 16])
        return [(r["images"], r["toy"]["miou"], r["toy"]["per_item"]) for r in out]
    first = rows()
    assert [images for images, _, _ in first] == [8, 16]
    assert rows() == first


def test_the_paired_section_gives_each_marks_difference():
    def row(images, miou, scaled):
        return {"images": images, "seconds": images / 5.0, "miou": miou, "novel_miou": miou - 5,
                "at_detection_size": {"miou": scaled, "novel_miou": scaled - 5}}
    pair = {"setup": "learning_rate 0.02", "seed": 0, "marks": [100, 200], "defaults_setup": "the defaults",
            "machine": "test machine",
            "rows": {"toy": {"defaults": [row(100, 40.0, 45.0), row(200, 50.0, 55.0)],
                             "tried": [row(100, 42.5, 44.0), row(200, 49.0, 57.0)]}}}
    lines = child_learning.paired_section([pair])
    table = [line for line in lines if line.startswith("| learning_rate 0.02")]
    assert len(table) == 2
    assert "| +2.5 (-1.0) |" in table[0] and "| -1.0 (+2.0) |" in table[1]
    assert "| 20 / 20 | M1 |" in table[0] and "Machines: M1 test machine." in lines[-2]
    assert "The defaults of the rows above: the defaults." in lines


def test_the_paired_section_puts_each_pair_under_the_defaults_it_was_run_against():
    def pair(setup, defaults_setup):
        row = {"images": 100, "seconds": 20.0, "miou": 40.0, "novel_miou": 35.0}
        return {"setup": setup, "seed": 0, "marks": [100], "defaults_setup": defaults_setup, "machine": "m",
                "rows": {"toy": {"defaults": [row], "tried": [dict(row, miou=41.0)]}}}
    lines = child_learning.paired_section([pair("lr 0.02", "old defaults"), pair("jitter 0.5", "new defaults"),
                                           pair("lr 0.01", "new defaults")])
    old, new = (lines.index(f"The defaults of the rows above: {name}.") for name in ("old defaults", "new defaults"))
    rows = [i for i, line in enumerate(lines) if line.startswith("| lr ") or line.startswith("| jitter")]
    assert rows[0] < old < rows[1] < rows[2] < new  # the kept change's pair under the defaults it was run against
    assert sum(line.startswith("| change |") for line in lines) == 2


def test_the_paired_section_names_each_pairs_machine():
    # pairs run on two machines stand in one table: their defaults' figures differ by machine
    def pair(setup, machine):
        row = {"images": 100, "seconds": 20.0, "miou": 40.0, "novel_miou": 35.0}
        return {"setup": setup, "seed": 0, "marks": [100], "defaults_setup": "d", "machine": machine,
                "rows": {"toy": {"defaults": [row], "tried": [dict(row, miou=41.0)]}}}
    lines = child_learning.paired_section([pair("lr 0.02", "fast one"), pair("size 384", "a slow one")])
    assert lines[-2] == "Machines: M1 a slow one; M2 fast one."
    assert [line.rsplit("|", 2)[-2].strip() for line in lines if line.startswith(("| lr", "| size"))] == ["M2", "M1"]


def test_a_pair_run_against_new_defaults_keeps_the_same_change_against_the_old_ones():
    # a change measured again after the defaults moved replaced its earlier pair (2026-12-22: the
    # SGD defaults' lr_step_iterations 4000 went when it ran against AdamW's)
    def pair(defaults_setup, machine, cells):
        return {"setup": "lr_step_iterations 4000", "seed": 0, "marks": [100], "defaults_setup": defaults_setup,
                "machine": machine, "rows": {cell: {"defaults": [], "tried": []} for cell in cells}}
    before = [pair("old defaults", "m", ["toy"]), pair(child_learning.QUICK_SETUP, "other machine", ["toy"]),
              pair(child_learning.QUICK_SETUP, "m", ["toy", "other cell"])]
    results = {"machine": "m", "paired": [dict(p) for p in before]}
    made = child_learning.new_pair(results, "lr_step_iterations 4000", 0, [100])
    assert results["paired"][:2] == before[:2]  # other defaults, another machine: kept
    assert results["paired"][2:] == [made] and len(results["paired"]) == 3  # the same pair: replaced once
    assert set(made["rows"]) == {"toy", "other cell"}  # keeping the cells this run will not redo
    assert (made["defaults_setup"], made["machine"], made["marks"]) == (child_learning.QUICK_SETUP, "m", [100])
    other_seed = child_learning.new_pair(results, "lr_step_iterations 4000", 1, [100])
    assert other_seed["rows"] == {} and len(results["paired"]) == 4


def test_the_scene_scales_phase_needs_the_rendered_tote(capsys):
    assert "include rendered_tote in --cells" in refused(["--phases", "scene_scales", "--cells", "novel_clutter"],
                                                         capsys)


def test_scaled_detectors_measure_each_scene_at_its_own_scale(tmp_path):
    from quickseg_ros.child import ChildConfig, ChildTrainer
    from quickseg_ros.child_eval import InstanceScene
    from quickseg_ros.tutor import TutorModel

    path = ChildTrainer(ChildConfig(train_size=(64, 48)), {1: "windex"}).save(tmp_path)
    rng = np.random.default_rng(0)
    scenes = []
    for _ in range(2):
        instances = np.zeros((48, 64), np.uint16)
        instances[10:30, 20:40] = 1
        scenes.append(InstanceScene(rng.integers(0, 255, (48, 64, 3), np.uint8), instances, {1: "windex"}))
    detectors = child_learning.PreparedDetectors(path, TutorModel.load())
    one, each = [1.0, 1.0], [1.0, 2.0]
    assert child_learning.quality_at_scales(detectors, scenes, one)["sizes"] == [[64, 48]]
    quality = child_learning.quality_at_scales(detectors, scenes, each)
    assert quality["sizes"] == [[64, 48], [128, 96]] and 0.0 <= quality["miou"] <= 100.0
    assert set(detectors.prepared) == {(64, 48), (128, 96)}  # one detector per input size
    timings = child_learning.paired_latency(detectors, scenes, [one, each], rounds=2)
    assert len(timings) == 2 and timings[0]["latency_ratio"] == 1.0
    assert all(t["latency_ms_p50"] > 0 and t["latency_ms_p90"] >= t["latency_ms_p50"] for t in timings)
    lines = child_learning.scene_scales_section([{"seed": 3, "images": 40, "reference_distance_m": 0.8,
                                                  "machine": "test machine",
                                                  "rows": [{"scale": "1 for all", **quality, **timings[1]}]}])
    (row,) = [line for line in lines if line.startswith("| 3 | 40 |")]
    assert "| 2 sizes, 64x48 to 128x96 |" in row and f"| {timings[1]['latency_ratio']:.2f}x |" in row
    assert "0.800 m" in lines[-2] and "test machine" in lines[-2]


def test_the_error_analysis_leaves_out_instances_lying_on_a_side_never_taught(tmp_path):
    from quickseg_ros.child import ChildConfig, ChildModel, ChildTrainer
    from quickseg_ros.child_eval import Confusion, InstanceScene, load_rendered_clutter

    labels = {1: "red_box", 2: "blue_box"}
    child = ChildModel.load(ChildTrainer(ChildConfig(train_size=(64, 48)), labels).save(tmp_path))
    rng = np.random.default_rng(0)
    image, instances = rng.integers(0, 255, (48, 64, 3), np.uint8), np.zeros((48, 64), np.uint16)
    instances[5:25, 5:25], instances[25:45, 30:60], instances[5:20, 40:60] = 1, 2, 3
    items = {1: "red_box", 2: "blue_box", 3: "blue_box"}
    plain = child_learning.error_analysis(child, [InstanceScene(image, instances, items)])
    assert "miou_as_taught" not in plain  # nothing lies on an unseen side: no second score
    found = child_learning.error_analysis(child, [InstanceScene(image, instances, items, frozenset({3}))])
    assert found["miou"] == plain["miou"]
    assert found["unseen_side_share"] == 15 * 20 / (20 * 20 + 20 * 30 + 15 * 20)
    # the same labels scored with instance 3's pixels left out, by hand
    predicted, kept = child.probabilities(image).argmax(axis=0), instances != 3
    truth = np.select([instances == 1, instances >= 2], [1, 2], 0)
    confusion = Confusion(3)
    confusion.add(truth[kept], predicted[kept])
    assert found["miou_as_taught"] == confusion.mean_iou([1, 2])
    assert set(found["per_item_as_taught"]) == {"red_box", "blue_box"}
    # the rendered tote's scenes say which instances lie with their unscanned side up
    scenes = load_rendered_clutter()
    unseen = [i for scene in scenes for i in scene.unseen_side_up]
    assert 0 < len(unseen) < sum(len(scene.instance_items) for scene in scenes) / 4
    assert all(set(scene.unseen_side_up) <= set(scene.instance_items) for scene in scenes)


@pytest.mark.parametrize("phases,reason", [("quik", "unknown phase(s) quik"),
                                           ("quick,forgt", "unknown phase(s) forgt"),
                                           ("long,quick", "run them one after the other")])
def test_a_phase_that_does_not_exist_or_clashes_is_refused_before_any_teaching(phases, reason, capsys):
    # a misspelt phase used to teach every item for minutes and then run nothing
    message = refused(["--phases", phases], capsys)
    assert "--phases" in message and reason in message


@pytest.mark.parametrize("minutes", ["ten", "10,5", "0,10", "5,5"])
def test_quick_minutes_must_be_increasing_positive_minutes(minutes, capsys):
    assert "--quick-minutes" in refused(["--phases", "long", "--quick-minutes", minutes], capsys)


@pytest.mark.parametrize("args", [["--late-after", "many"], ["--late-after", "5000,2000"],
                                  ["--late-after", "0"], ["--late-images", "0"], ["--late-arms", "restart"]])
def test_the_late_phases_marks_must_be_increasing_positive_image_counts(args, capsys):
    assert args[0] in refused(["--phases", "late", *args], capsys)


def test_the_long_phase_reports_every_mark_of_its_own_beside_the_quick_curve():
    # the quick curve's table lists only the quick marks: a run to 60 minutes would lose 40 and 60
    row = {"seconds": 0, "images": 0, "images_per_s": 0.0, "miou": 50.0, "per_item": {}, "novel_miou": 40.0}
    quick = {"rendered_tote": [{**row, "seconds": 600, "images": 14000, "miou": 51.0}]}
    long = {"verdict": "Trained longer", "setup": "the defaults, trained to 60 minutes",
            "rows": {"rendered_tote": [{**row, "seconds": 600, "images": 14500, "miou": 52.0},
                                       {**row, "seconds": 3600, "images": 88000, "miou": 55.0}]}}
    lines = child_learning.long_run_lines(long, quick, {})
    assert lines[0].startswith("Trained longer: the defaults, trained to 60 minutes")
    assert "| rendered_tote | 10 | 52.0 (40.0), 14500 | 51.0 (40.0), 14000 |" in lines
    assert "| rendered_tote | 60 | 55.0 (40.0), 88000 | - |" in lines


def test_the_late_phase_trains_one_checkpoint_on_twice_differing_in_the_learning_rate_alone(tmp_path):
    # the item taught late: the step policy counted from its arrival against from the first step
    taught, bases, scenes, labels = toy_cell()
    config = child_learning.ChildConfig(lr_step_iterations=1, lr_gamma=0.5)
    cell = child_learning.late_arrival(taught, labels, bases, scenes["toy"], "toy", "blue_box", 8, [4, 8],
                                       tmp_path, child_options={"lr_step_iterations": 1, "lr_gamma": 0.5},
                                       arms=("arrival", "first_step"))
    assert cell["arrival"]["images"] == 8 and cell["arrival_step"] == 2  # batches of 4
    assert cell["arrival"]["late"] == 0.0  # in the scene, never taught yet
    # its pixels went to the old item, which its own score leaves out
    assert cell["arrival"]["old_alone"] > cell["arrival"]["old"]
    restarted, first_step = cell["arms"]["from its arrival"], cell["arms"]["from the first step"]
    assert restarted["learning_rate"] == pytest.approx(config.learning_rate)
    assert first_step["learning_rate"] == pytest.approx(config.learning_rate * 0.5 ** 2)
    for arm in (restarted, first_step):
        assert [row["images"] for row in arm["rows"]] == [12, 16]
        assert all(row["late"] == row["late"] for row in arm["rows"])  # scored once taught
    assert set(cell["arms"]) == {"from its arrival", "from the first step"}
    # resumed: the checkpoint at the arrival is reused, the arms measured kept, the missing one run
    checkpoint = next(tmp_path.glob("child_*.pt"))
    written = checkpoint.stat().st_mtime_ns
    more = child_learning.late_arrival(taught, labels, bases, scenes["toy"], "toy", "blue_box", 8, [4, 8],
                                       tmp_path, earlier=cell)
    assert checkpoint.stat().st_mtime_ns == written and more["arrival"] == cell["arrival"]
    assert {k: v for k, v in more["arms"].items() if k in cell["arms"]} == cell["arms"]
    hour = more["arms"]["from the first step, as 22000 steps in"]
    assert hour["learning_rate"] == pytest.approx(0.0) and [r["images"] for r in hour["rows"]] == [12, 16]
    floored = more["arms"]["the defaults (from the first step, the floor), as 22000 steps in"]
    assert floored["learning_rate"] == pytest.approx(config.learning_rate * config.lr_min_fraction)
    late = {"late_item": "blue_box", "arrival_images": 8, "date": "2026-12-22", "cells": {"toy": cell}}
    lines = child_learning.late_arrival_lines(late)
    assert lines[0].startswith("## An item taught late in a long session: `blue_box` after 8 images")
    assert sum(line.startswith("| toy | from its arrival | 0.001 | ") for line in lines) == 2
    assert sum(line.startswith("| toy | from the first step | 0.00025 | 8 | ") for line in lines) == 1


def test_an_item_left_out_is_not_counted_against_the_others():
    from quickseg_ros.child_eval import InstanceScene, semantic_scores

    instances = np.zeros((4, 10), np.uint16)
    instances[:, :4], instances[:, 4:7] = 1, 2  # red 16 pixels, blue 12, background 12
    predicted = np.zeros((4, 10), np.uint16)
    predicted[:, :6] = 1  # red over red and half the blue
    predicted[:, 9] = 1  # and 4 pixels of background
    scene = InstanceScene(np.zeros((4, 10, 3), np.uint8), instances, {1: "red_box", 2: "blue_box"})
    labels = {1: "red_box", 2: "blue_box"}
    plain = semantic_scores([scene], lambda image: predicted, labels)
    assert plain["per_item"] == pytest.approx({"red_box": 100 * 16 / 28, "blue_box": 0.0})
    assert "per_item_without_left_out" not in plain
    alone = semantic_scores([scene], lambda image: predicted, labels, left_out=("blue_box",))
    assert alone["per_item"] == plain["per_item"]
    assert alone["per_item_without_left_out"] == pytest.approx({"red_box": 100 * 16 / 20})


def test_the_forgetting_bench_refuses_an_item_it_has_not_and_a_budget_too_small(capsys):
    import forget_item

    cases = [(["--after-images", "10"], "must be at least 100")]
    if (child_learning.DATA / "rendered_dev" / "teach").is_dir():  # the item list is the dataset's
        cases.append((["--item", "glue"], "--item must be one of the rendered items"))
    for argv, reason in cases:
        with pytest.raises(SystemExit) as stop:
            forget_item.main(argv)
        assert stop.value.code == 2 and reason in capsys.readouterr().err


def test_the_forgetting_bench_reports_each_arm_in_a_row():
    import forget_item

    row = {"others_alone": 61.23, "others_all": 58.0, "forgotten_iou": 0.0,
           "forgotten_pixels": {"background": 20.4, "other items": 79.6, "itself": 0.0}}
    lines = forget_item.report_lines({"item": "windex", "date": "2026-12-24 03:23", "machine": "AMD EPYC",
                                      "prefix_images": 10000, "after_images": 5000, "seed": 1,
                                      "detection_size": [560, 416], "rows": {"at the forget": {"forgotten": row}}})
    assert "| at the forget | forgotten | 61.2 | 58.0 | 0.0 | 20 / 80 / 0 |" in lines

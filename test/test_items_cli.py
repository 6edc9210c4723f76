"""quickseg_items, the operator's shell tool over the annotator's services: its table, its usage
errors and its answer when no annotator runs (the graph test drives it against a real one),
and its review sheet of an item's stored views, read from the store itself."""
import subprocess
import sys
from pathlib import Path

from quickseg_msgs.srv import ListItems
from quickseg_ros.nodes.items import item_table

BIN = Path(sys.executable).parent


def test_the_item_table_has_a_line_per_item_in_class_order():
    reply = ListItems.Response(class_ids=[1, 4], labels=["windex", "composition_book"], image_counts=[60, 7],
                               learnt=[True, False], validation_iou=[87.25, float("nan")])
    assert item_table(reply) == ("class  label             images  learnt  validation IoU\n"
                                 "    1  windex                60  yes               87.2\n"
                                 "    4  composition_book       7  no                   -")
    reply.validation_iou = []  # an annotator older than the field
    assert item_table(reply).splitlines()[1] == "    1  windex                60  yes                  -"
    assert item_table(ListItems.Response()) == "no items taught yet"


def test_a_missing_label_is_a_usage_error_and_no_annotator_is_said_plainly():
    for words, reason in ((["forget"], "forget needs the item's label"),
                          (["rename", "windx"], "rename needs the item's label and its new one"),
                          (["forget", "a", "b"], "forget takes one label"), (["list", "a"], "list takes no label")):
        usage = subprocess.run([str(BIN / "quickseg_items"), *words], capture_output=True, text=True, timeout=60)
        assert usage.returncode == 2 and reason in usage.stderr, (words, usage.stderr)
    # a namespace no annotator runs in
    alone = subprocess.run([str(BIN / "quickseg_items"), "list", "--timeout", "1", "--ros-args", "-r",
                            "__ns:=/no_cell_here"], capture_output=True, text=True, timeout=60)
    assert alone.returncode == 2, alone.stderr
    assert "no /no_cell_here/list_items service within 1 s: is the tutor_annotator running" in alone.stderr


def stored_views(store_dir: Path) -> None:
    """crayons: 13 views from cam0 and 2 from cam3; windex: 1."""
    from test_item_store import make_record

    from quickseg_ros.item_store import ItemStore

    with ItemStore(store_dir) as store:
        for k in range(15):
            record = make_record(k, 96, 128, label="crayons")
            record.camera = "cam0" if k < 13 else "cam3"
            store.add(record)
        store.add(make_record(20, 96, 128, label="windex"))


def test_the_review_sheet_has_a_row_per_camera_and_columns_of_views_with_their_masks_tinted(tmp_path):
    import cv2
    import numpy as np

    from quickseg_ros.item_review import CAPTION, TILE, review_sheet
    from quickseg_ros.item_store import ItemStore

    stored_views(tmp_path)
    with ItemStore(tmp_path) as store:
        records = store.load_class(1)
    assert [r.label for r in records] == ["crayons"] * 15
    sheet = review_sheet(records, "crayons", columns=12)
    # cam0's 13 views in two rows (12 + 1), then cam3's 2
    assert sheet.shape == (CAPTION + 3 * TILE[1], 12 * TILE[0], 3) and sheet.dtype == np.uint8
    assert sheet[CAPTION + 2 * TILE[1]:, 2 * TILE[0]:].max() == 24, "cam3's row holds two views"
    assert sheet[CAPTION + TILE[1]:CAPTION + 2 * TILE[1], TILE[0]:].max() == 24, "cam0's 13th view alone"
    first = records[0]  # mask at the view's top-left quarter: tinted there, untouched in the opposite corner
    tile = sheet[CAPTION:CAPTION + TILE[1], :TILE[0]].astype(int)
    plain = cv2.resize(first.image, TILE, interpolation=cv2.INTER_AREA).astype(int)
    assert np.abs(tile[30, 40] - plain[30, 40]).max() > 20 and np.abs(tile[90, 140] - plain[90, 140]).max() <= 1


def test_review_writes_the_picture_and_refuses_an_unknown_item_or_a_missing_store(tmp_path):
    import cv2

    stored_views(tmp_path / "store")
    out = tmp_path / "crayons.png"
    done = subprocess.run([str(BIN / "quickseg_items"), "review", "Crayons", "--store", str(tmp_path / "store"),
                           "-o", str(out)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"wrote {out}: 15 views of 'crayons' from 2 camera(s)\n"
    assert cv2.imread(str(out)).shape == (22 + 3 * 120, 12 * 160, 3)
    unknown = subprocess.run([str(BIN / "quickseg_items"), "review", "glue", "--store", str(tmp_path / "store")],
                             capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert (unknown.returncode, unknown.stdout) == (1, "no item 'glue' (items: crayons, windex)\n")
    missing = subprocess.run([str(BIN / "quickseg_items"), "review", "crayons", "--store", str(tmp_path / "typo")],
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "no item store in" in missing.stderr
    assert not (tmp_path / "typo").exists(), "a mistyped folder is not made into an empty store"

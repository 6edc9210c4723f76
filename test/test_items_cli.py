"""quickseg_items, the operator's shell tool over the annotator's services: its table, its usage
errors and its answer when no annotator runs (the graph test drives it against a real one)."""
import subprocess
import sys
from pathlib import Path

from quickseg_msgs.srv import ListItems
from quickseg_ros.nodes.items import item_table

BIN = Path(sys.executable).parent


def test_the_item_table_has_a_line_per_item_in_class_order():
    reply = ListItems.Response(class_ids=[1, 4], labels=["windex", "composition_book"], image_counts=[60, 7],
                               learnt=[True, False])
    assert item_table(reply) == ("class  label             images  learnt\n"
                                 "    1  windex                60  yes\n"
                                 "    4  composition_book       7  no")
    assert item_table(ListItems.Response()) == "no items taught yet"


def test_a_missing_label_is_a_usage_error_and_no_annotator_is_said_plainly():
    usage = subprocess.run([str(BIN / "quickseg_items"), "forget"], capture_output=True, text=True, timeout=60)
    assert usage.returncode == 2 and "forget needs the item's label" in usage.stderr
    # a namespace no annotator runs in
    alone = subprocess.run([str(BIN / "quickseg_items"), "list", "--timeout", "1", "--ros-args", "-r",
                            "__ns:=/no_cell_here"], capture_output=True, text=True, timeout=60)
    assert alone.returncode == 2, alone.stderr
    assert "no /no_cell_here/list_items service within 1 s: is the tutor_annotator running" in alone.stderr

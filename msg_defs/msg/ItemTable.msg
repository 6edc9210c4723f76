# The cell's items as its item store has them, the whole table each time: published
# transient-local on `items` by the tutor annotator, at its start and whenever an item is taught
# anew, renamed or forgotten, so a node that starts later has it too. No node learns, pastes or
# reports a forgotten class, and a renamed class keeps its id.

# Stamp of this table.
std_msgs/Header header
# Class ids of the items, ascending (0, the background, is not listed).
uint16[] class_ids
# Their labels, parallel to class_ids.
string[] labels
# Class ids of the forgotten items (ForgetItem), ascending; never given to another item.
uint16[] forgotten_class_ids
# Their labels when they were forgotten, parallel to forgotten_class_ids.
string[] forgotten_labels

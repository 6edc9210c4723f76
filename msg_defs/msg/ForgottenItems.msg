# Every item the cell has forgotten (ForgetItem), the whole list each time: published
# transient-local on forgotten_items by the tutor annotator, at its start and after each forget,
# so a node that starts later learns it too. No node learns, pastes or reports these classes.

# Stamp of this list.
std_msgs/Header header
# Class ids of the forgotten items, ascending; never given to another item.
uint16[] class_ids
# Their labels, parallel to class_ids.
string[] labels

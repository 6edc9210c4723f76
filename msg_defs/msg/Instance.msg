# One detected instance of a learnt item in an image.

# Class id of the item (index into the trainer's class table; 0 is background and never used here).
uint16 class_id
# Item label as taught with TeachItem (for example "duct_tape").
string label
# Value of this instance's pixels in InstanceArray.instance_labels (1..N, unique per image).
uint16 instance_id
# Confidence in [0, 1]: the tutor box score times the mean child class probability inside the mask.
float32 score
# Bounding box in pixels of the source image: left column.
int32 x
# Bounding box: top row.
int32 y
# Bounding box width in pixels.
int32 width
# Bounding box height in pixels.
int32 height
# Number of pixels assigned to this instance (its visible area).
uint32 visible_pixels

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
# Where to pick it with a suction cup: the instance's pixel farthest from every pixel that is not its
# own (other items, the background, the image's border), column and row in the source image. Unlike
# the box's centre or the mask's centroid, it always lies on the item's visible pixels.
int32 pick_x
int32 pick_y
# That pixel's distance in pixels to the nearest pixel that is not the instance's: a cup of radius r
# pixels lies wholly on the visible item where r < pick_clearance_px.
float32 pick_clearance_px

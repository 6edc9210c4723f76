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
# The pick in 3D, where the server had a depth image registered to the source image and the camera's
# intrinsics (DetectInstances' depth and camera_info, or the server's depth_topic): false when it had
# none, or too few depth points lay on one plane round the pick (pick_3d_note says why).
bool pick_3d_valid
string pick_3d_note
# The point on the item's surface under the pick pixel, metres, in the source image's frame
# (header.frame_id: the camera's optical frame, x right, y down, z forward). It is where the pick
# pixel's ray meets the plane fitted to the depth of the instance's own pixels round the pick (its
# seat: within pick_clearance_px, at least 4 pixels), so a missing or noisy depth pixel there does not
# move it, and depth points off that plane (a neighbour's edge) are left out.
geometry_msgs/Point pick_position
# That plane's unit normal, pointing from the surface towards the camera: approach along -pick_normal.
geometry_msgs/Vector3 pick_normal
# pick_clearance_px in metres at the pick's depth (a lower bound where the surface is tilted).
float32 pick_clearance_m
# RMS distance in metres of the seat's depth points to that plane: how flat the seat is.
float32 pick_flatness_m

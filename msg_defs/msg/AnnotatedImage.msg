# One single-item image labelled by the tutor (semi-supervised labelling).

# Stamp and frame id of the camera frame that was annotated.
std_msgs/Header header
# Name of the camera that took the image (for example "cam0").
string camera
# Item label supplied by the person teaching (the only human input).
string label
# Class id assigned to the label by the item store.
uint16 class_id
# The camera image (rgb8 or bgr8).
sensor_msgs/Image image
# The fused item mask (mono8, 255 = item, 0 = background), clipped to final_box.
sensor_msgs/Image mask
# Box around the tutor's mask, [x, y, width, height] in pixels (box_m).
int32[4] mask_box
# Box predicted by the tutor's box head, [x, y, width, height] in pixels (box_b).
int32[4] tutor_box
# Box after fusion by priorities, [x, y, width, height] in pixels.
int32[4] final_box
# Fusion rule applied: "box_b" (p_m < p_b), "intersection" (p_m = p_b) or "box_m" (p_m > p_b).
string fusion_rule
# Mask priority p_m used by the fusion.
float32 mask_priority
# Box priority p_b used by the fusion.
float32 box_priority
# Tutor mean foreground probability inside the mask, in [0, 1].
float32 mask_score
# Tutor box confidence, in [0, 1].
float32 box_score

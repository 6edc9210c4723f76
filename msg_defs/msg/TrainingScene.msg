# One synthetic cluttered scene made by occlusion-aware clutter synthesis.

# Stamp of creation; frame id of the base image's camera.
std_msgs/Header header
# The scene image (rgb8).
sensor_msgs/Image image
# Per-pixel class id (16UC1, same size as image, 0 = background).
sensor_msgs/Image class_labels
# Grid size M of the M x M paste grid used (3, 4 or 5; 0 for a single-item image).
uint8 grid_size
# Class ids with at least one visible pixel in class_labels, ascending.
uint16[] class_ids

# All instances found in one image, with dense label images for grasp planning.

# Stamp and frame id copied from the source image.
std_msgs/Header header
# The instances, ordered by descending score.
Instance[] instances
# Per-pixel class id (16UC1, same size as the source image, 0 = background).
sensor_msgs/Image class_labels
# Per-pixel instance id (16UC1, 0 = no instance, k = instances[i].instance_id).
sensor_msgs/Image instance_labels
# Version of the child checkpoint that produced this result (0 = none).
uint32 model_version
# Wall-clock inference time in milliseconds, all stages.
float32 inference_ms

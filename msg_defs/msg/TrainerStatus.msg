# Progress of the online child trainer, published at about 1 Hz.

# Stamp of this report.
std_msgs/Header header
# Optimiser steps taken since the trainer's first start (kept across restarts).
uint64 iteration
# Training images consumed since the first start.
uint64 images_seen
# Mean training loss over the last reporting window.
float32 loss
# Training throughput over the last reporting window, in images per second.
float32 images_per_second
# Class table: class_ids[i] is the id of class_labels[i] (background, id 0, is not listed).
uint16[] class_ids
# Class table: item labels, parallel to class_ids.
string[] class_labels
# Version of the newest checkpoint written (0 = none yet).
uint32 model_version
# Path of the newest checkpoint written (empty = none yet).
string checkpoint_path
# Mean IoU in percent on the last validation pass (NaN = not validated yet).
float32 validation_miou
# Each item's IoU in percent on that validation pass, parallel to class_ids (NaN = not in the
# validation scenes yet). The scenes are synthetic: an optimistic measure, whose rise says an item
# taught is being learnt. An item taught later enters the validation scenes within minutes.
float32[] validation_class_iou

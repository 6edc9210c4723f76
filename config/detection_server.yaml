# Instance-detection server (executable detection_server): DetectInstances for grasp planners.
# Taken at run time too (quickseg_param set detection_server NAME VALUE, or ros2 param set), for the
# next request: every setting from stream_rate_hz to test_time_flip, and depth_sync_s. The others
# are read at start.
detection_server:
  ros__parameters:
    tutor_checkpoint: ""       # empty = the shipped tutor
    checkpoint_dir: ""         # newest child_NNNNNN.pt here is served at start; empty = $QUICKSEG_HOME/checkpoints
    # a checkpoint pinned at start: a version ("12") or a .pt file's name in checkpoint_dir; empty =
    # the pin a serve_checkpoint call left there (pinned_*.pt), if any, else the trainer's newest
    serve_checkpoint: ""
    camera: cam0               # latest frame for requests without an image; streaming input
    stream: false
    stream_rate_hz: 2.0
    max_pixels: 16777216
    min_instance_pixels: 80
    box_threshold: 0.3
    tutor_mosaic: true         # one tutor pass over all classes' masked regions; false = one image per class
    # connected_components: each connected piece of a class one instance, no tutor pass (the tutor
    # is not loaded); tutor_boxes: the paper's split, the tutor's boxes on the masked regions split
    # touching items of one class. On both test sets connected components gave the better mask
    # AP50 in every run but one, in a third of the time: 55.1 / 60.4 against 52.1 / 60.1, 78 / 32 ms
    # p50 against 215 / 107 on 2 AVX2 cores (tote / piles, bench/results/child.md, "Instances")
    instance_split: connected_components
    frame_stale_s: 2.0
    # a request without an image that gives frame_not_before (after a pick: a frame taken since)
    # waits this long for a camera frame stamped at or after it, and for its depth
    fresh_frame_wait_s: 2.0
    # [x, y, width, height]: only this rectangle of the images is looked at (the tote, where the
    # camera sees more), for requests that give no roi; [0, 0, 0, 0] = the whole image
    region: [0, 0, 0, 0]
    # items look this many times smaller to this camera than to the turntable cameras:
    # (turntable focal px / distance to the item) / (this camera's focal px / distance);
    # the child's input is enlarged by it (the rendered tote: 1.75, bench/results/child.md)
    detection_scale: 1.0
    # the distance from the camera to the items at which detection_scale holds: a request's
    # camera_distance_m (a camera on the arm, totes at several heights) scales it in proportion;
    # 0 = requests must not give one (bench/results/child.md, "Scale from each scene's camera distance")
    reference_distance_m: 0.0
    smoothing_sigma: 3.0       # class probabilities smoothed (Gaussian, child input px) before labelling; 0 = none
    # the class probabilities follow the image's colour edges over this many cells of the child's
    # stride 4 (a guided filter) on their way to its input size: +0.9 to +3.4 mIoU for 8-14 ms on
    # 2 AVX2 cores (bench/results/child.md, "Where the child errs"); 0 = plain bilinear
    edge_radius: 4
    # a second child pass on the mirrored image, averaged in: more mIoU for the time of that pass
    # (bench/results/child.md, "Test-time flip"); on where the detection has the time for it
    test_time_flip: false
    # depth registered to the camera's image (16UC1 millimetres or 32FC1 metres, e.g. a depth
    # camera's aligned_depth_to_color/image_raw): requests without an image then get each pick in
    # 3D (Instance's pick_position, pick_normal), the depth frame nearest the colour frame in time
    # within depth_sync_s; empty = none (a request can still send its own depth and camera_info)
    depth_topic: ""
    camera_info_topic: ""      # the camera's intrinsics for those picks; empty = <camera>/camera_info
    depth_sync_s: 0.05
    torch_threads: 0

# Tutor annotator (executable tutor_annotator): labels single-item frames while teaching.
# Taken at run time too (quickseg_param set tutor_annotator NAME VALUE, or ros2 param set), for the
# next frames: mask_priority, box_priority, mask_threshold, refine_* and gate_*. The others are read
# at start.
tutor_annotator:
  ros__parameters:
    cameras: [cam0, cam1, cam2, cam3, cam4]
    store_dir: ""              # empty = $QUICKSEG_HOME/store (~/.quickseg/store)
    tutor_checkpoint: ""       # empty = the shipped tutor
    mask_priority: 1.0         # p_m > p_b: final box = box around the mask (bench/results/tutor.md)
    box_priority: 0.5
    mask_threshold: 0.1        # tutor probability above which a pixel is the item (bench/results/tutor.md: 0.05-0.5 swept)
    refine_band: 30            # GrabCut refinement of the tutor's mask, px either side of its edge; 0 = off
    refine_iterations: 3       # (bench/results/tutor.md: mask and box mIoU on novel items, with and without)
    refine_min_agreement: 0.0  # a refined mask with less IoU with the tutor's is not taken; 0: always taken
    gate_min_pixels: 100
    gate_max_area_fraction: 0.5
    gate_min_box_agreement: 0.3
    gate_min_mask_score: 0.5
    max_pixels: 16777216
    batch_size: 5              # one frame per camera per tutor call
    queue_size: 60             # one revolution of 5 cameras x 12 steps
    stale_after_s: 3.0
    store_poll_s: 2.0          # seconds between looks for items changed in the store otherwise (an import); 0 = never
    torch_threads: 0           # 0 = torch default

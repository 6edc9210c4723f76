# Child trainer (executable child_trainer): online training, checkpoints.
child_trainer:
  ros__parameters:
    checkpoint_dir: ""         # empty = $QUICKSEG_HOME/checkpoints
    store_dir: ""              # empty = $QUICKSEG_HOME/store; "none" = live annotated_images only
    store_poll_s: 2.0          # seconds between looks for views reaching the store otherwise (an import); 0 = never
    start_checkpoint: ""       # a new child starts from this child start or tutor; empty = the shipped start of this shape
    # backbone, head_channels, width, height, optimizer, frozen_stages, weight_average_iterations:
    # the network, which a resumed child keeps from its checkpoint (with a warning); the training
    # settings apply to a resumed child as to a new one
    backbone: resnet18_half    # ResNet-18 at half width; resnet18 (with head_channels 128) has a shipped start too
    head_channels: 64
    width: 320
    height: 240
    batch_size: 4
    optimizer: adamw          # or sgd, the paper's (momentum 0.9, weight decay 1e-4): learning_rate 0.02 with it
    learning_rate: 0.001      # AdamW's; SGD's 0.02 (0.01 for the ResNet-18 child) (bench/HISTORY.md)
    lr_step_iterations: 2000
    lr_gamma: 0.5
    lr_min_fraction: 0.0625    # the step policy's floor (1/16 of learning_rate): an item taught hours in still learns
    lr_restart_on_new_class: false  # true: the full rate again at each new item (costs the old items, bench/HISTORY.md)
    lr_warmup_iterations: 0    # the learning rate ramped up over these first steps; 0 = none
    frozen_stages: 1          # stem + this many stages frozen: cheaper steps (bench/HISTORY.md)
    precision: auto           # bf16 where the CPU computes it (AVX512-BF16, AMX), else fp32; or bf16 / fp32
    hard_pixel_fraction: 1.0   # loss over the hardest share of pixels (hard example mining); 1 = all
    iou_loss_weight: 0.0       # Lovasz-softmax (per-class IoU) loss added to the cross entropy; 0 = none
    fit_new_classes: true     # a new class's classifier row fitted on the first batch it shows in
    loss_stride: 4            # the loss at 1/this of the labels' size; 4 = the head's grid, soft targets (cheaper)
    precise_bn_batches: 10    # the head's BN statistics recomputed from the last batches before checkpoints; 0 = as trained
    weight_average_iterations: 0  # checkpoints from a moving average of the weights over about this many steps; 0 = none
    checkpoint_interval_s: 60.0
    keep_checkpoints: 5
    save_timeout_s: 60.0       # how long save_checkpoint waits for the loop's next write
    scene_queue_size: 16
    validation_every: 10
    validation_scenes: 24
    validation_interval_s: 30.0
    torch_threads: 0

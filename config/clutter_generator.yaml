# Clutter generator (executable clutter_generator): synthetic training scenes.
clutter_generator:
  ros__parameters:
    store_dir: ""              # empty = $QUICKSEG_HOME/store
    backgrounds_dir: ""        # empty = the shipped tote/bin/surface photos
    width: 320                 # = the trainer's width and height
    height: 240
    grid_sizes: [3, 4, 5]
    min_visible_fraction: 0.3
    cell_fill: 1.5
    rate_hz: 10.0
    workers: 1
    store_poll_s: 1.0
    credit_timeout_s: 3.0

# Clutter generator (executable clutter_generator): synthetic training scenes.
clutter_generator:
  ros__parameters:
    store_dir: ""              # empty = $QUICKSEG_HOME/store
    backgrounds_dir: ""        # empty = the shipped tote/bin/surface photos
    width: 320                 # = the trainer's width and height
    height: 240
    grid_sizes: [3, 4, 5]
    min_visible_fraction: 0.3
    size_from: view            # items keep the size the cameras saw them at; "cell": the paper's grid cell
    scale_range: [0.7, 1.3]
    cell_fill: 1.5             # used with size_from "cell"
    max_empty_cell_fraction: 0.5
    item_colour_jitter: 0.35
    edge_blend_fraction: 0.0   # share of pasted items whose edge is blended (soft), not cut hard
    squash_range: [1.0, 1.0]   # pasted items' rows squashed by a factor in this range (foreshortening); 1 = none
    grid_extent: [1.0, 1.0]    # share of the frame's sides the paste grid spans, per scene (a pile); 1 = whole frame
    rate_hz: 10.0
    workers: 1
    store_poll_s: 1.0
    credit_timeout_s: 3.0

name: quickseg sample turntable recording
description: 5 cameras around a rotating platform, one item at a time, 12 platform
  steps per revolution
cameras:
- cam0
- cam1
- cam2
- cam3
- cam4
steps_per_revolution: 12
revolution_s: 10.0
image_size:
- 640
- 480
items:
- label: composition_book
  folder: 00_composition_book
  split: novel
- label: crayons
  folder: 01_crayons
  split: known
- label: duct_tape
  folder: 02_duct_tape
  split: novel
- label: epsom_salts
  folder: 03_epsom_salts
  split: known
- label: expo_eraser
  folder: 04_expo_eraser
  split: novel
- label: laugh_out_loud_jokes
  folder: 05_laugh_out_loud_jokes
  split: known
- label: tennis_ball_container
  folder: 06_tennis_ball_container
  split: known
- label: windex
  folder: 07_windex
  split: novel
source: rendered from JSK Lab's textured scans of real ARC 2017 items (start-jsk/jsk_apc,
  BSD-3-Clause)

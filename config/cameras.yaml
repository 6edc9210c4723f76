# Five camera drivers around the rotating platform (nodes cam0_driver .. cam4_driver, as
# started by `camera_drivers --ros-args --params-file config/cameras.yaml`).
# source_type: sample (the shipped recording) | folder | bag | opencv; see camera_driver.py.
/**:
  ros__parameters:
    source_type: sample
    source: ""
    trigger: timer          # or platform_step: one frame per /platform/step message
    rate_hz: 1.2            # the paper's platform: 12 steps per 10 s revolution
    loop: false
    encoding: rgb8
cam0_driver:
  ros__parameters:
    camera_name: cam0
cam1_driver:
  ros__parameters:
    camera_name: cam1
cam2_driver:
  ros__parameters:
    camera_name: cam2
cam3_driver:
  ros__parameters:
    camera_name: cam3
cam4_driver:
  ros__parameters:
    camera_name: cam4

platform_stepper:
  ros__parameters:
    steps_per_revolution: 12
    revolution_s: 10.0
    total_steps: 0          # 0 = run forever
    step_topic: /platform/step

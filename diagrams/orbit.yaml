# A ground-truth orbit: the drone circles the subject's true start position with the gimbal on it,
# while perception and localization run (and are scored) without steering the flight.
# A 1.75 m subject dances in place (dance_b); the drone orbits it at 5 m, 2 m up, with the gimbal camera on it.
# Every field and its range is documented in ttl_drake/scenario.py.
duration: 20.0
random_seed: 0
camera:
  width: 1280
  height: 720
  fov_y_deg: 50.0
  processing_width: 304
  processing_height: 176
  fps: 30.0
subject:
  clip: dance_b
  height: 1.75
  path: !Standing
    position: [0.0, 0.0]
    heading_deg: 0.0
flight: !ScriptedOrbit
  radius: 5.0
  altitude: 2.0
  angular_rate_deg: 14.0
  start_azimuth_deg: 0.0
  ramp_time: 3.0
output:
  video: true
  overlay_ground_truth: true

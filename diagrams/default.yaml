# The embedded default scenario: `ttl-drake simulate` runs this.
# The paper's loop on rendered pixels: a 1.75 m subject dances while slowly turning; the drone
# starts 5 m in front of it, flies the sideways initialization manoeuvre to learn the subject's
# height and position (BlazePose + lifter + scale estimation), then follows scripted
# through-the-lens commands: orbit the virtual camera 45 deg, raise it to 30 deg and zoom in,
# then switch to subject-oriented tracking, which keeps the view as the subject turns.
# Every field, its unit and its range is documented in ttl_drake/scenario.py.
duration: 20.0
random_seed: 0
camera: {width: 1280, height: 720, fov_y_deg: 50.0, processing_width: 304, processing_height: 176, fps: 30.0}
subject:
  clip: dance_b
  height: 1.75
  path: !Turning {position: [0.0, 0.0], heading_deg: 0.0, yaw_rate_deg: 12.0}
perception:
  detector: !BlazePoseDetector {mode: crop}
localization: {nav_noise_std: 0.04}
# Compute budgets of the paper's onboard computers (Table I): results appear with their latency.
budget: {preset: paper}
flight: !ThroughTheLens
  start_distance: 5.0
  start_altitude: 2.0
  commands:
    - !View {at: 8.0, azimuth_deg: 45}
    - !View {at: 11.0, elevation_deg: 30, zoom: 1.25}
    - !Track {at: 14.0}

# The browser UI's scenario: `ttl-drake simulate diagrams/ui_demo.yaml --ui`, then open the URL.
# A 1.75 m subject stands for the first 8 s, then walks slowly around a 16 m x 8 m loop (46 s
# along the first side); the drone is launched 5 m ahead and to the subject's left, flies the
# initialization manoeuvre while the subject stands (the paper's advice: a subject walking
# during the manoeuvre moves with or against the camera and biases the scale), then takes the
# UI's commands (Fly to this view / Track subject / Stop). Chosen to run in real time on a 2-core
# machine: a 480x270 camera at 30 fps (about 12 ms a render), projected 2D joints instead of
# BlazePose (another 30 ms a frame), the `measured` compute budget, no video file.
# Every field is documented in ttl_drake/scenario.py.
duration: 300.0
random_seed: 0
camera:
  width: 480
  height: 270
  fov_y_deg: 50.0
  processing_width: 304
  processing_height: 176
  fps: 30.0
subject:
  clip: walk
  height: 1.75
  path: !WalkPath
    waypoints: [[0.0, 0.0], [16.0, 0.0], [16.0, 8.0], [0.0, 8.0]]
    speed: 0.35
    closed: true
    start_s: 8.0
flight: !ThroughTheLens
  start_distance: 5.0
  start_azimuth_deg: 30.0
  start_altitude: 2.0
perception:
  detector: !ProjectedDetector
    noise_px: 1.0
budget:
  preset: measured
output:
  video: false
  overlay_ground_truth: false

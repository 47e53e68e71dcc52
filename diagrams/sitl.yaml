# Software in the loop: the through-the-lens loop on a real autopilot's simulator, seen by Drake's
# renderer from the pose the autopilot reports (LOCAL_POSITION_NED, attitude, gimbal attitude).
# Rehearse a shot with it before flying:
#   ttl-drake fly diagrams/sitl.yaml                      # ArduCopter SITL on tcp:127.0.0.1:5760
#   ttl-drake fly diagrams/sitl.yaml --ui                 # ... from the browser (the UI's commands)
#   ttl-drake fly diagrams/sitl.yaml --mavlink udpin:127.0.0.1:14540 --autopilot px4   # PX4 SIH
# The world is the autopilot's local frame (x east, y north, z up; origin = its home): the
# subject dances 6 m east of home, facing the drone, which takes off facing east. The scripted
# commands are timed from the engagement (after the takeoff), not from the start of the run.
duration: 60.0
random_seed: 0
camera: {width: 640, height: 360, fov_y_deg: 50.0, processing_width: 304, processing_height: 176, fps: 10.0}
subject:
  clip: dance_b
  height: 1.75
  # A slow dance: at full speed, from 6 m on this 640x360 camera, every scale window was rejected
  # (heights below 1.4 m, the lifter's bias: issue 11), so the subject was never localized and the
  # scripted views were never flown (simulated: 0 of 30 s localized at speed 1, from 7.5 s at 0.3).
  speed: 0.3
  path: !Standing {position: [6.0, 0.0], heading_deg: 180.0}
perception:
  detector: !BlazePoseDetector {mode: crop}
budget: {preset: paper}
vehicle: !MavlinkVehicle
  url: "tcp:127.0.0.1:5760"
  video: render
  # Arming needs `ttl-drake fly --allow-arming`: a file can never allow it.
  takeoff_altitude: 2.5
  geofence_radius: 25.0
  max_altitude: 10.0
  # ArduCopter's position controller follows a feed-forward it can shape within its own jerk
  # limit (PSC_JERK_XY 5 m/s^3); at 2.5 m/s^2 a 1.2 m move overshot by 1.5 m in SITL.
  max_acceleration: 1.0
flight: !ThroughTheLens
  init_start: 1.0
  max_acceleration: 1.0
  # Plans at 1.3 m/s: ArduCopter overshot a 1.5 m/s plan by 13 % (the vehicle's limit stays 1.5).
  max_speed: 1.3
  commands:
    - !View {at: 12.0, azimuth_deg: 40}
    - !View {at: 18.0, elevation_deg: 20, zoom: 1.2}
    - !Track {at: 24.0}

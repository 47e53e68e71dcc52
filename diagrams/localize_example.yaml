# A short flight that writes a recording for `ttl-drake localize` (README: Localize your own
# footage): a standing 1.8 m subject, the sideways initialization manoeuvre, 30 fps frames with
# their camera poses and the subject's ground truth in <out>/recording/.
duration: 9.0
camera: {width: 640, height: 360, processing_width: 304, processing_height: 176, fps: 30}
subject: {clip: walk, height: 1.8, path: !Standing {}}
perception: {detector: !ProjectedDetector {noise_px: 0.5}}
flight: !ThroughTheLens {start_distance: 4.5}
output: {video: false, recording: true}

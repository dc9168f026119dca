# peghole run --config examples/jobs/arm_plate.yaml
# The whole cycle on the plate with a slower, narrower search and a tighter clearance.
scene:
  workpiece: plate
  max_offset_m: 0.10
  max_yaw_deg: 15.0
workcell:
  clearance_m: 0.0003
skill:
  search:
    pattern: spiral
hand_eye:
  mode: assumed
  error: {translation_m: 0.001, rotation_deg: 0.3, spread: fixed}

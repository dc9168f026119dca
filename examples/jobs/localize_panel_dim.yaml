# peghole localize --config examples/jobs/localize_panel_dim.yaml
# The panel under dim light, with a larger hand-eye error than the default.
scene: {workpiece: panel}
camera: {light: dim}
camera_pose:
  hand_eye: {translation_m: 0.002, rotation_deg: 0.5, spread: gaussian}

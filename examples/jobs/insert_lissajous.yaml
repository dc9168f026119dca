# peghole insert --config examples/jobs/insert_lissajous.yaml
# One insertion with the Lissajous search, the arm starting above the estimate.
workpiece: plate
hole: p2
position_error_m: 0.002
axis_error_deg: 1.0
start: above
skill:
  search:
    pattern: lissajous
workcell:
  friction: 0.3

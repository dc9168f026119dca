# peghole campaign --config examples/jobs/campaign_localize_plate.yaml --out runs/campaign-plate
# Localize trials of the plate at reduced image size: a quick check of a Ray cluster or a change.
kind: localize
trials: 4
seed: 0
trial:
  scene: {workpiece: plate}
  camera: {width: 320, height: 240}
  scan: {n_views: 4}

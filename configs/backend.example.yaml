# The fusion service for the Shelf rig of the test fixtures.
calibration: ../.cache/shelf-campus/shelf/calibration_shelf.json   # tools/fetch-shelf-campus.sh
sync:
  max_skew_s: 0.067
association:
  gate: 0.05

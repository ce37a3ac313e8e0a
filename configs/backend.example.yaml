# The fusion service for the Shelf rig of the test fixtures.
calibration: ../../shared/data/mmpose-shelf-campus/shelf/calibration_shelf.json
sync:
  max_skew_s: 0.067
association:
  gate: 0.05

# The seed station at full resolution (MER-1070-10GC, 3840 x 2748, 16 mm lenses), driven by
# the simulator; for a real box set driver: genicam, cti and device, and real serial URLs.
station:
  name: seed-station
  data_dir: station-data
  turntable:
    url: socket://127.0.0.1:5020
    unit_id: 1
    timeout_s: 0.3
    retries: 3
    poll_interval_s: 0.02
    arrival_tolerance_deg: 0.05
    move_timeout_s: 10.0
    max_speed_dps: 60.0
    max_accel_dps2: 240.0
    axis_position_mm: [0.0, 0.0]
    axis_tolerance_mm: 15.0
  panel:
    url: socket://127.0.0.1:5021
    width: 20
    lines: 4
  lights:
    channels: {left: 0, right: 1, top: 2}
  cameras:
    - name: front
      driver: sim
      width: 3840
      height: 2748
      focal_mm: 16.0
      pixel_um: 1.67          # MER-1070-10GC
      position_mm: [0.0, 170.0, -1150.0]
      look_at_mm: [0.0, 170.0, 0.0]
      focal_tolerance_rel: 0.05
    - name: oblique
      driver: sim
      width: 3840
      height: 2748
      focal_mm: 16.0
      pixel_um: 1.67
      position_mm: [0.0, 760.0, -880.0]
      look_at_mm: [0.0, 110.0, 0.0]
      focal_tolerance_rel: 0.05
  calibration_block:
    size_mm: [40.0, 60.0, 30.0]
    position_mm: [95.0, 0.0]
    rotation_deg: 0.0
  calibration:
    # The seed used 4 x 5 squares of 20 mm; with these 16 mm lenses that board fixes
    # the principal point only to 4-7 px. 12 x 9 squares of 9 mm brings it inside 2 px
    # (station calibrate camera --sim, tests/calibration).
    board_squares: [12, 9]
    board_square_mm: 9.0
    min_images: 15
    max_rms_px: 0.5
    max_age_days: 180
  # Read only by the simulator (station sim, --sim; docs/config.md): the true lens of
  # each camera, which calibration must recover. A real station leaves it out.
  sim:
    seed: 0
    cameras:
      front:
        distortion: [-0.28, 0.12, 0.0004, -0.0003, 0.0]
        principal_offset_px: [12.0, -9.0]
      oblique:
        distortion: [-0.22, 0.08, -0.0002, 0.0005, 0.0]
        principal_offset_px: [-15.0, 6.0]

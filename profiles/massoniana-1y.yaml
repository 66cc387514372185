# One-year-old Pinus massoniana seedlings (the seed paper's plants): 72 views at 5 deg,
# adaptive settle after every step, plant height / ground diameter / stem length / H:D.
profile:
  name: massoniana-1y
  species: massoniana
  description: One-year Pinus massoniana container seedling
  scan:
    step_deg: 5.0
    views: 72
    speed_dps: 45.0
    accel_dps2: 180.0
  settle:
    mode: adaptive
    threshold_px: 0.3
    consecutive_frames: 3
    frame_interval_s: 0.05
    max_wait_s: 8.0
    fixed_delay_s: 3.0
    # predictive settle: the species' sway damping ratio, mean and spread (the simulated
    # population, seeds 200-399: 0.058 +- 0.007; docs/settle.md "Identification")
    damping_prior: 0.058
    damping_prior_sd: 0.007
  capture:
    exposure_us: 20000
    gain_db: 0.0
    lights: [left, right]
    image_format: png
  traits:
    leaf_area: false
    ground_slice_mm: 5.0
    # EXAMPLE grading thresholds, not a standard: the nursery sets its own values
    # (docs/config.md, traits.grading). Grades are tried in order, first match wins.
    grading:
      example: true
      grades:
        - name: "I"
          min: {ground_diameter_mm: 4.0, plant_height_mm: 200.0}
        - name: "II"
          min: {ground_diameter_mm: 3.0, plant_height_mm: 150.0}
      otherwise: cull
  calibration_max_age_days: 90

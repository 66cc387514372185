# Foxtail millet (grass-like, strap leaves; shared/seeds/004): 72 views at 5 deg, plant
# height to the pot rim and leaf area.
profile:
  name: millet
  species: millet
  description: Foxtail millet seedling, grass-like with strap leaves
  scan:
    step_deg: 5.0
    views: 72
    speed_dps: 45.0
    accel_dps2: 120.0
  settle:
    mode: adaptive
    threshold_px: 0.3
    consecutive_frames: 3
    frame_interval_s: 0.05
    max_wait_s: 10.0
    fixed_delay_s: 4.0
    # predictive settle: the species' sway damping ratio, mean and spread (the simulated
    # population, seeds 200-399: 0.057 +- 0.006; docs/settle.md "Identification")
    damping_prior: 0.057
    damping_prior_sd: 0.006
  capture:
    exposure_us: 20000
    gain_db: 0.0
    lights: [left, right, top]
  reconstruct:
    # a grass's culm stands in the open among its leaf bases, not inside a needle crown:
    # the crown's stem inferred from bark-coloured votes (docs/reconstruction.md, "The stem
    # hidden in the crown") finds only leaf bases here (within 0.3 mm of a true leaf), and
    # the skeleton followed them up the leaves (tuning seedlings 5101-5111: stem length
    # 123 % over the truth with the step, 11 % without)
    hidden_stem: false
    qc:
      # a culm ends 10-60 mm above the rim (20-70 mm tall on a soil 5-11 mm below it), so
      # the stem density is checked where every culm is, not up to 45 mm: above a short
      # culm the check had counted the leaf-base points of the step turned off above
      stem_density_to_mm: 15.0
  traits:
    leaf_area: true
    ground_slice_mm: 5.0
    # EXAMPLE grading thresholds, not a standard: the grower sets its own values
    # (docs/config.md, traits.grading). Grades are tried in order, first match wins.
    grading:
      example: true
      grades:
        - name: "A"
          min: {plant_height_mm: 180.0, leaf_area_mm2: 5000.0}
        - name: "B"
          min: {plant_height_mm: 120.0}
      otherwise: cull
  calibration_max_age_days: 90

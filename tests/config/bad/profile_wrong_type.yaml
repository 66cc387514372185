profile:
  name: x
  species: massoniana
  scan:
    step_deg: five

profile:
  name: x
  species: millet
  capture:
    lights: left

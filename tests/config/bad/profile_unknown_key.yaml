profile:
  name: x
  species: massoniana
  settle:
    treshold_px: 0.3

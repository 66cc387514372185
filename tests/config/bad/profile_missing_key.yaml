profile:
  species: massoniana

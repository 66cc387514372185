profile:
  name: x
  species: oak

profile:
  name: [x

station:
  name: s
  turntable: {url: /dev/ttyUSB0}
  cameras:
    - {name: f, driver: genicam, width: 640, height: 480, focal_mm: 16, pixel_um: 5, position_mm: [0, 0, -500], look_at_mm: [0, 0, 0]}

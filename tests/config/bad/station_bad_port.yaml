station:
  name: s
  turntable: {url: "socket://127.0.0.1:99999"}
  cameras:
    - {name: f, driver: sim, width: 640, height: 480, focal_mm: 16, pixel_um: 5, position_mm: [0, 0, -500], look_at_mm: [0, 0, 0]}

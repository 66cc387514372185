station:
  name: s
  turntable:
    url: tcp://1.2.3.4
  cameras:
    - {name: f, driver: sim, width: 10, height: 100, focal_mm: 16, pixel_um: 5, position_mm: [0,0,-1], look_at_mm: [0,0,0]}

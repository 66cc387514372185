# A real box: USB-RS485 adapter for the turntable controller, USB-serial front panel,
# two GenICam cameras through a vendor's GenTL producer. Adjust paths and serials.
station:
  name: box-1
  data_dir: /var/lib/station
  turntable:
    url: /dev/ttyUSB0
    unit_id: 1
    baudrate: 115200
    timeout_s: 0.3
    retries: 3
  panel:
    url: /dev/ttyACM0
  lights:
    channels: {left: 0, right: 1, top: 2}
  cameras:
    - name: front
      driver: genicam
      cti: /opt/galaxy/GxGVTL.cti
      device: "FCS22080001"
      pixel_format: BayerRG8
      width: 3840
      height: 2748
      focal_mm: 16.0
      pixel_um: 1.67
      exposure_us: 20000
      position_mm: [0.0, 170.0, -1150.0]
      look_at_mm: [0.0, 170.0, 0.0]
    - name: oblique
      driver: genicam
      cti: /opt/galaxy/GxGVTL.cti
      device: "FCS22080002"
      pixel_format: BayerRG8
      width: 3840
      height: 2748
      focal_mm: 16.0
      pixel_um: 1.67
      exposure_us: 20000
      position_mm: [0.0, 760.0, -880.0]
      look_at_mm: [0.0, 110.0, 0.0]

# Example: four OAK-D Pro (USB) cameras in a ring, FSYNC driven by a trigger box on /dev/ttyACM0.
# Replace each device_id with your devices' MXIDs (`rig devices` lists what is attached).
name: oak-4cam
description: four OAK-D Pro cameras, hardware-synced by a trigger box, MJPEG colour + aligned depth
cameras:
  - id: cam0
    kind: oak
    device_id: 14442C10D13EABCE00
    connection: usb
    fps: 30
    colour: {resolution: 1280x800, encoding: mjpeg, jpeg_quality: 92}
    depth: {resolution: 640x400, preset: fast_accuracy, subpixel: true, lr_check: true}
    exposure: {mode: manual, exposure_us: 8000, iso: 400}
    sync_role: input
  - {id: cam1, kind: oak, device_id: 14442C10D13EABCE01, connection: usb, sync_role: input}
  - {id: cam2, kind: oak, device_id: 14442C10D13EABCE02, connection: usb, sync_role: input}
  - {id: cam3, kind: oak, device_id: 192.168.1.43, connection: poe, sync_role: input, colour: {encoding: h265}}
trigger_box:
  port: /dev/ttyACM0
  baud: 115200
  rate_hz: 30
  on_loss: fallback_software
storage: {takes_dir: /data/takes, min_free_gb: 50}
daemon: {host: 127.0.0.1, port: 8765}

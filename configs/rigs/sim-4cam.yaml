# Four simulated OAK-D-like cameras in a ring around a 2 m stage, hardware-synced by a trigger box.
name: sim-4cam
description: four simulated RGB-D cameras on a 2.4 m ring, 1.3 m high, looking at the stage centre
cameras:
  - {id: cam0, kind: sim, pose: {position_m: [0.0, -2.4, 1.3], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam1, kind: sim, pose: {position_m: [2.4, 0.0, 1.3], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam2, kind: sim, pose: {position_m: [0.0, 2.4, 1.3], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam3, kind: sim, pose: {position_m: [-2.4, 0.0, 1.3], look_at_m: [0.0, 0.0, 0.95]}}
trigger_box: {port: sim, rate_hz: 30}
storage: {takes_dir: takes, min_free_gb: 2}
daemon: {host: 127.0.0.1, port: 8765}
sim:
  seed: 7
  subjects:
    - kind: anny
      name: performer
      motion: turn_around
      motion_duration_s: 8
      garments:
        bottom: {kind: skirt}
  boards:
    - name: floor-board
      target: aprilgrid-6x6
      motion: {kind: static, centre_m: [0.8, -0.75, 0.0]}

# Eight simulated OAK-D-like cameras on a 2.4 m ring, alternating 0.9 m and 1.7 m high, hardware-synced.
name: sim-8cam
description: eight simulated RGB-D cameras every 45 degrees, two heights, looking at the stage centre
cameras:
  - {id: cam0, kind: sim, pose: {position_m: [0.000, -2.400, 0.9], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam1, kind: sim, pose: {position_m: [1.697, -1.697, 1.7], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam2, kind: sim, pose: {position_m: [2.400, 0.000, 0.9], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam3, kind: sim, pose: {position_m: [1.697, 1.697, 1.7], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam4, kind: sim, pose: {position_m: [0.000, 2.400, 0.9], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam5, kind: sim, pose: {position_m: [-1.697, 1.697, 1.7], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam6, kind: sim, pose: {position_m: [-2.400, 0.000, 0.9], look_at_m: [0.0, 0.0, 0.95]}}
  - {id: cam7, kind: sim, pose: {position_m: [-1.697, -1.697, 1.7], look_at_m: [0.0, 0.0, 0.95]}}
trigger_box: {port: sim, rate_hz: 30}
storage: {takes_dir: takes, min_free_gb: 2}
daemon: {host: 127.0.0.1, port: 8765}
sim:
  seed: 8
  subjects:
    - kind: anny
      name: performer
      motion: walk_in_place
      garments:
        bottom: {kind: trousers}

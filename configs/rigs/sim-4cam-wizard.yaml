# The sim-4cam ring with nobody on stage and an operator carrying an AprilGrid through the volume: rehearse the
# calibration wizard (`rig daemon --config configs/rigs/sim-4cam-wizard.yaml --sim-clip-frames 48`, then
# `rig stream start` and `rig calibrate wizard`). The live clip is a time-lapse of the operator's poses.
name: sim-4cam-wizard
description: four simulated RGB-D cameras on a 2.4 m ring and an operator carrying a calibration board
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
  subjects: []
  boards:
    - name: calibration-board
      target: aprilgrid-6x6
      motion: {kind: carried, seed: 7, duration_s: 400, poses_per_camera: [1, 2], between_poses: 2, between_tilt_deg: 15}

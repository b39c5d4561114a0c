# Per-frame multi-view TSDF fusion, the defaults (6 mm voxels): see docs/reconstruction.md.
kind: reconstruct-preset
description: TSDF fusion at 6 mm with free-space carving and closing of unseen surface
method: tsdf
mesh_format: ply
params:
  voxel_size_m: 0.006
  trunc_voxels: 4.0
  depth_upsample: 2
  weight_threshold: 0.5
  carve_free_space: true
  fill_unobserved: true

# Fine TSDF fusion for final meshes: 4 mm voxels, fused point clouds saved too, glTF output.
kind: reconstruct-preset
description: final meshes at 4 mm voxels with the fused point cloud, as glTF binary
method: tsdf
mesh_format: glb
params:
  voxel_size_m: 0.004
  trunc_voxels: 5.0
  point_cloud: true

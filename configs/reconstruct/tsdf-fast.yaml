# Faster TSDF fusion for previews: 8 mm voxels, no free-space carving, decimated meshes.
kind: reconstruct-preset
description: quick preview meshes (8 mm voxels, no carving, decimated to 60k triangles)
method: tsdf
mesh_format: ply
params:
  voxel_size_m: 0.008
  carve_free_space: false
  fill_unobserved: false
  decimate_triangles: 60000

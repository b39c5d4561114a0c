# Faster TSDF fusion for previews: 8 mm voxels, no free-space carving, depth integrated at its own resolution,
# decimated meshes.
kind: reconstruct-preset
description: quick preview meshes (8 mm voxels, no carving, no depth upsampling, decimated to 60k triangles)
method: tsdf
mesh_format: ply
params:
  voxel_size_m: 0.008
  carve_free_space: false
  fill_unobserved: false
  depth_upsample: 1
  decimate_triangles: 60000

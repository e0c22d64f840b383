# The built-in procedural walk (no download), 10 cameras, the paper's grid.
name: demo
experiment: evaluate
data:
  source: builtin
  builtin_seconds: 4.0
  frame_step: 4
rig:
  n_cameras: 10
grid:
  shape: [96, 96, 128]
  voxel_size: 0.015
  # fallback_shape: the method's (default: frames this grid cuts, raised hands or arms spread,
  # are carved again on a 128 x 128 x 144 grid of the same voxels; paper: null, this grid alone).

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
  # Frames this grid cuts (raised hands, arms spread) are carved again on a larger grid of
  # the same voxels; null: the paper's grid alone.
  fallback_shape: [128, 128, 144]

# The paper's Table 1 (§4.2): every frame of the nine Table 1 sequences present in
# $JAXSKEL_DATA/cmu (06_04 is not available), the paper's grid and 10 cameras.
name: table1
experiment: evaluate
data:
  source: cmu
  cmu_dir: null          # null: $JAXSKEL_DATA/cmu
  sequences: [01_01, 02_01, 02_05, 03_01, 05_02, 13_17, 13_18, 13_29, 16_11]
  frame_step: 1
  max_frames: null
rig:
  n_cameras: 10
grid:
  shape: [96, 96, 128]
  voxel_size: 0.015
  # fallback_shape: the method's (default: frames this grid cuts, raised hands or arms spread,
  # are carved again on a 128 x 128 x 144 grid of the same voxels; paper: null, this grid alone).

# The development split ($JAXSKEL_DATA/cmu-dev): CMU trials that are not in Table 1, for choosing
# parameters and rules; Table 1 (table1.yaml) stays the test set. Every frame, like table1.yaml;
# subset with --set data.frame_step=20.
extends: table1.yaml
name: cmu_dev
data:
  cmu_dir: $JAXSKEL_DATA/cmu-dev   # $JAXSKEL_DATA: the data folder (jaxskel.datasets.data_root)
  sequences: [02_03, 05_10, 05_15, 16_15, 16_35, 61_05, 61_10]

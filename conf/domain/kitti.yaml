# KITTI odometry (Velodyne HDL-64E), a common LPR benchmark beyond the paper:
#   <data_root>/KITTI/dataset/sequences/<seq>/velodyne/*.bin, poses/<seq>.txt (camera frame: x, z on the ground)
# Training on sequences 03-10, evaluation single-session on 00 (90 s exclusion, revisit within
# 10 m), with MulRan's preparation. docs/datasets.md.
name: kitti
source:
  kind: kitti
  root: ${data_root}
  train_sequences: ["03", "04", "05", "06", "07", "08", "09", "10"]
  test_sequences: ["00"]
  velodyne: sequences/{seq}/velodyne
  poses: poses/{seq}.txt
  times: sequences/{seq}/times.txt
  exclusion_s: 90
  sensor_range: 120
preprocess: {ground_range: 80, max_range: 25}
thresholds: {train_positive: 10, train_negative: 20, test: 10}

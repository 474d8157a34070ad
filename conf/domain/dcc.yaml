# MulRan DCC (Ouster OS1-64), raw scans in the official layout (<data_root>/MulRan/DCC01/Ouster/*.bin +
# global_pose.csv) or the InCloud one (DCC/DCC_01/Ouster + scan_poses.csv); detected per sequence.
# Preparation as the CL-LPR works: 0.1-80 m, ground plane removed, <= 25 m, voxel-downsampled to
# 4096 points, centred, scaled to [-1, 1]. Training on sequence 01; evaluation single-session on
# 02 and 03 (90 s exclusion, revisit within 10 m). docs/datasets.md.
name: dcc
source:
  kind: mulran
  root: ${data_root}
  environment: DCC
  train_sequences: ["01"]
  test_sequences: ["02", "03"]
  layout: auto
  pose_tolerance_s: 0.1
  exclusion_s: 90
  exclude_scans: [1567496784952532897]   # dropped by InCloud's MulRan pre-process as faulty
  sensor_range: 80
preprocess: {ground_range: 80, max_range: 25}
thresholds: {train_positive: 10, train_negative: 20, test: 10}   # paper
expected_counts: {train: 5500, test: 15000}                      # paper, Table III

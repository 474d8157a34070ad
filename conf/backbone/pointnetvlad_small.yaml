# A reduced PointNetVLAD for the CPU demo (NOT the paper's size): 256-d point features, 8 clusters
# (8 rather than 16: the calibration of docs/benchmark.md, where 16 let fine-tuning forget under 5 points).
name: pointnetvlad_small
lr_scale: 1.0    # the network's step is optim.lr x lr_scale
model:
  _target_: kdfplus_pl.models.pointnetvlad.PointNetVLAD
  feature_dim: 256
  num_clusters: 8
  output_dim: 256
  gating: true
  input_transform: true
  feature_transform: true

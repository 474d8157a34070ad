# A reduced PointNetVLAD for the CPU demo (NOT the paper's size): 256-d point features, 16 clusters.
name: pointnetvlad_small
model:
  _target_: kdfplus_pl.models.pointnetvlad.PointNetVLAD
  feature_dim: 256
  num_clusters: 16
  output_dim: 256
  gating: true
  input_transform: true
  feature_transform: true

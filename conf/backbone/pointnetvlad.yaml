# PointNetVLAD as published: 1024-d point features, NetVLAD with 64 clusters, context gating, 256-d output.
name: pointnetvlad
model:
  _target_: kdfplus_pl.models.pointnetvlad.PointNetVLAD
  feature_dim: 1024
  num_clusters: 64
  output_dim: 256
  gating: true
  input_transform: true
  feature_transform: true

# PointNetVLAD as published: 1024-d point features, NetVLAD with 64 clusters, context gating, 256-d output.
name: pointnetvlad
lr_scale: 1.0    # the network's step is optim.lr x lr_scale
model:
  _target_: kdfplus_pl.models.pointnetvlad.PointNetVLAD
  feature_dim: 1024
  num_clusters: 64
  output_dim: 256
  gating: true
  input_transform: true
  feature_transform: true

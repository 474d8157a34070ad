# CASSPR (Xia et al. 2023): MinkLoc3D's sparse pyramid + a PointNet point branch, point <-> voxel
# cross-attention after conv0 (2 layers, 2 heads, feed-forward 64) and 3 lightweight self-attention
# layers (8 heads), GeM, 256-d. The authors' sizes with cross-attention on (their USyd config) on
# Cartesian 0.01 voxels; cross_attention=false self_attention_layers=6 is their Oxford config (docs/backbones.md).
name: casspr
lr_scale: 1.0    # the network's step is optim.lr x lr_scale
model:
  _target_: kdfplus_pl.models.casspr.CASSPR
  voxel_size: 0.01
  planes: [32, 64, 64]
  layers: [1, 1, 1]
  num_top_down: 1
  conv0_kernel_size: 5
  feature_size: 256
  cross_attention: true
  cross_heads: 2
  cross_ff_dim: 64
  cross_layers: 2
  self_attention_layers: 3
  self_attention_heads: 8
  engine: auto

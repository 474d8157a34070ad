# CASSPR at the results/demo scale (NOT the published size): the published network on 0.08 voxels for
# 512-point clouds, for the same occupancy reason as minkloc3d_small (docs/backbones.md).
defaults:
  - casspr
  - _self_

name: casspr_small
model:
  voxel_size: 0.08

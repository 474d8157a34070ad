# MinkLoc3D at the results/demo scale (NOT the published size): the published network on 0.08 voxels
# for 512-point clouds. That keeps the published occupancy: 4096 points at 0.01 give ~2.0 points per
# occupied voxel on these clouds, 512 points at 0.08 give ~2.2; at 0.01 nearly every one of 512
# points is an isolated voxel and the network barely learns (docs/backbones.md, the voxel probe).
defaults:
  - minkloc3d
  - _self_

name: minkloc3d_small
model:
  voxel_size: 0.08
# Its step: optim.lr x 4 (4e-3 at the demo and results presets). At 1e-3 it learns the benchmark's domains
# less well, alone (joint training) and one after another: docs/benchmark.md, "Generator version 3".
lr_scale: 4.0

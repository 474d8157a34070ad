# MinkLoc3D as published (InCloud configuration): 0.01 voxels in normalised coordinates, a sparse FPN with
# planes 32/64/64 (one block each), one top-down pass, first kernel 5, GeM, 256-d output.
# engine: auto = spconv on a GPU when installed, the pure-PyTorch engine otherwise (docs/sparse_convolution.md).
name: minkloc3d
lr_scale: 1.0    # the network's step is optim.lr x lr_scale
model:
  _target_: kdfplus_pl.models.minkloc3d.MinkLoc3D
  voxel_size: 0.01
  planes: [32, 64, 64]
  layers: [1, 1, 1]
  num_top_down: 1
  conv0_kernel_size: 5
  feature_size: 256
  engine: auto

# @package _global_
# The README's main job: the 4-step protocol on the embedded synthetic benchmark, trimmed for a
# 2-core laptop CPU (KDF+ about 11 minutes, 12 with the benchmark's generation). NOT the paper's
# sizes: a reduced PointNetVLAD (pointnetvlad_small), 512 points, 10 epochs, the batch capped at 64;
# see docs/choices.md. The benchmark is calibrated on this preset (docs/benchmark.md).
defaults:
  - override /backbone: pointnetvlad_small
  - override /trainer: demo

data:
  preset: default
  preprocess:
    num_points: 512

trainer:
  max_epochs: 10

batch:
  limit: 64             # paper: 256; a domain here has ~770 training clouds, so 256 leaves 3 steps an epoch

optim:
  lr: 1.0e-3            # with 10 epochs instead of 60, the paper's 1e-4 barely moves (docs/choices.md)
  lr_milestones: [6]    # the paper drops at half-time (30 of 60); here after 6 of 10

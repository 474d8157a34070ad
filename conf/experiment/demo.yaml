# @package _global_
# The README's main job (with method=kdf_plus): the 4-step protocol on the embedded synthetic
# benchmark, trimmed to fit a 2-core laptop CPU in under 15 minutes. NOT the paper's sizes: a reduced
# PointNetVLAD (pointnetvlad_small), fewer points per cloud and fewer epochs; see docs/choices.md.
defaults:
  - override /backbone: pointnetvlad_small
  - override /trainer: demo

data:
  preset: default
  preprocess:
    num_points: 512

optim:
  lr: 1.0e-3            # with 16 epochs instead of 60, the paper's 1e-4 barely moves (docs/choices.md)
  lr_milestones: [8]    # the paper drops at half-time (30 of 60); here after 8 of 16

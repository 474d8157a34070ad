# @package _global_
# The results preset: one protocol run in about 4 minutes on 2 CPU cores, for the tables of
# docs/results.md (mean ± std over seeds, several methods). Like the demo, NOT the paper's sizes:
# pointnetvlad_small, 512 points, 6 epochs per domain (docs/choices.md).
defaults:
  - override /backbone: pointnetvlad_small
  - override /trainer: demo

trainer:
  max_epochs: 6
  enable_progress_bar: false

batch:
  limit: 64             # as the demo: a domain has ~770 training clouds (docs/choices.md)

data:
  preset: default
  preprocess:
    num_points: 512

optim:
  lr: 1.0e-3
  lr_milestones: [3]

output:
  root: outputs/results

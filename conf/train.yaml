# Root config of `kdfplus-train`. The training settings are the paper's (§ IV-C):
# Adam, LR 1e-4 dropping ×0.1 at epoch 30 of 60, weight decay 1e-3, batch 16 growing ×1.4 to 256.
# experiment=demo trims sizes for a laptop CPU (see conf/experiment/demo.yaml).
defaults:
  # loss, optim, batch, eval, checkpoint: typed blocks with their defaults and ranges (kdfplus_pl/config_schema.py)
  - kdfplus_schema@loss: loss
  - kdfplus_schema@optim: optim
  - kdfplus_schema@batch: batch
  - kdfplus_schema@eval: eval
  - kdfplus_schema@checkpoint: checkpoint
  - _self_
  - protocol: synthetic_4step
  - backbone: pointnetvlad
  - method: finetune
  - trainer: default
  - optim/optimizer: adam   # optim.optimizer: any torch.optim class (conf/optim/optimizer/)
  - optim/scheduler: multistep
  - logger: csv
  - experiment: null
  - domain: null          # kdfplus-prepare domain=<name>: prepare that one domain (conf/domain/)

seed: 0                                     # seeds every draw: a seeded run gives the same numbers twice on one CPU model
# Where the real datasets live, in their public layouts (docs/datasets.md); the real domains'
# source.root defaults to it. Not needed for the embedded synthetic benchmark.
data_root: ${oc.env:KDFPLUS_DATA_ROOT,null}
log_every_n_steps: 10                       # training steps between two logged rows of the losses
# Each loss term's gradient norm over the backbone, at every logged step (grad_norm/<term> in the logs):
# how L_PR, L_KD and L_Rehearsal share the step. One more backward pass a term at those steps; numbers unchanged.
log_grad_norms: false

data:
  root: ${oc.env:KDFPLUS_DATA,data_cache}   # where prepared domain stores live
  preset: default                           # synthetic benchmark size: tiny | default | large
  generator: 3                              # synthetic benchmark version (docs/benchmark.md); earlier ones stay selectable
  augment: true                             # InCloud / MinkLoc3D training augmentations
  num_workers: 0                            # DataLoader worker processes (numbers unchanged)
  preprocess:                               # the one preprocessing path of every source
    num_points: 4096                        # points a cloud (paper: 4096)
    min_range: 0.1                          # metres: nearer returns are dropped
    max_range: 25.0                         # capped further by each sensor's range
    remove_ground: true                     # a RANSAC ground plane is fitted and its points dropped
    ground_distance: 0.2                    # metres from the plane that count as ground
    ransac_iterations: 250
  validation:                               # places held out of each domain's training region (docs/datasets.md)
    fraction: 0.1                           # share of the training clouds; 0: no validation split
    regions: 1                              # each region costs a ring of train_negative around it
    seed: 0                                 # where the held-out regions are drawn

# loss (margin 0.2, max_nonfinite_steps 10), optim (the paper's: lr 1e-4, weight_decay 1e-3, lr_milestones
# [30], lr_gamma 0.1; optim/optimizer=adam|adamw|sgd, optim/scheduler=multistep|cosine), batch (start 16,
# rate 1.4, limit 256, threshold 0.7), eval (split both, batch_size 256, all_domains false, untrained true)
# and checkpoint (every_n_train_steps null, keep_domain_checkpoints false): declared, with their ranges and
# what each means, in kdfplus_pl/config_schema.py. Override them as any key: optim.lr=1e-3.

output:
  root: outputs                             # run folders go under it
  run_dir: null                             # explicit run folder; default: deterministic name under output.root
  figures: true                             # draw recall_matrix.png, recall_matrix_val.png and curves.png at the end

hydra:
  run:
    dir: ${output.root}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${output.root}/hydra-multirun/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false

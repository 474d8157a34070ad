# @package _global_
# The paper's Table II layout on the embedded benchmark: every method × seeds, each one protocol run
# with the `results` preset (a Hydra multirun). The other backbones' columns at the same scale:
#   kdfplus-train experiment=table2 backbone=minkloc3d_small      (or casspr_small; docs/backbones.md)
#   kdfplus-train experiment=table2                               (sequential)
#   kdfplus-train experiment=table2 hydra/launcher=parallel       (2 runs at a time on this machine)
#   kdfplus-report outputs/results/*/results.json --figures docs/figures
# Runs are resumable: rerun the same command after an interruption.
defaults:
  - results
  - _self_

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: finetune,lwf,ewc,incloud,ccl,micl,kdf,kdf_plus
      seed: 0,1,2

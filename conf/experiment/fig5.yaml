# @package _global_
# The paper's Fig. 5: the KDF+ components bolted onto InCloud and MICL (a Hydra multirun):
#   kdfplus-train experiment=fig5 [hydra/launcher=parallel]
defaults:
  - results
  - _self_

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: incloud,incloud_plus,micl,micl_plus
      seed: 0,1,2

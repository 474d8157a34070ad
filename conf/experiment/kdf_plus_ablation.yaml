# @package _global_
# The paper's Table V: full KDF+ and its four ablations, one protocol run each (a Hydra multirun):
#   kdfplus-train experiment=kdf_plus_ablation            (add experiment-wide overrides as usual)
# The paper ran it on MinkLoc3D; PointNetVLAD stands in until that backbone lands (docs/results.md).
defaults:
  - override /method: kdf_plus

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: kdf_plus,kdf_plus_random_sampling,kdf_plus_no_rehearsal,kdf_plus_mix,kdf_plus_max_replacement

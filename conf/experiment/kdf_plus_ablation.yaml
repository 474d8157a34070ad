# @package _global_
# The paper's Table V: full KDF+ and its four ablations, plus the two fusion rows (without fusion, and the
# weight chosen on held-out data), one protocol run each (a Hydra multirun):
#   kdfplus-train experiment=kdf_plus_ablation            (add experiment-wide overrides as usual)
# On MinkLoc3D (minkloc3d_small: 0.08 voxels for 512 points, docs/backbones.md), as the paper ran it, with the `results` preset's schedule (6 epochs per domain, 512
# points; docs/results.md); `backbone=pointnetvlad_small` gives the same rows on the demo's network.
defaults:
  - results
  - override /backbone: minkloc3d_small
  - override /method: kdf_plus
  - _self_

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: kdf_plus,kdf_plus_random_sampling,kdf_plus_no_rehearsal,kdf_plus_mix,kdf_plus_max_replacement,kdf_plus_no_fusion,kdf_plus_auto_fusion

# @package _global_
# The paper's Table IV: sensitivity of KDF+ to the rehearsal weight ω (a Hydra multirun):
#   kdfplus-train experiment=kdf_plus_omega
# The paper ran it on MinkLoc3D; PointNetVLAD stands in until that backbone lands (docs/results.md).
defaults:
  - override /method: kdf_plus

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method.rehearsal.weight: 0.01,0.05,0.08,0.1,0.5

# @package _global_
# The paper's Table IV: sensitivity of KDF+ to the rehearsal weight ω (a Hydra multirun):
#   kdfplus-train experiment=kdf_plus_omega
# On MinkLoc3D (minkloc3d_small: 0.08 voxels for 512 points, docs/backbones.md), as the paper ran it, with the `results` preset's schedule (6 epochs per domain, 512
# points; docs/results.md); `backbone=pointnetvlad_small` gives the same rows on the demo's network.
defaults:
  - results
  - override /backbone: minkloc3d_small
  - override /method: kdf_plus
  - _self_

# Its own folder: every ω row is `kdf_plus` on seed 0, so beside Table II's runs they would read as
# extra seeds (kdfplus-report refuses that; collect them with --tag _w<ω>).
output:
  root: outputs/omega

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method.rehearsal.weight: 0.01,0.05,0.08,0.1,0.5

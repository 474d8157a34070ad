# Table V row: KDF+ with the fusion weight chosen at each boundary on the memory and the current
# validation split (this package's, not the paper's; docs/methods.md). The preset fuses at α = 0.5.
defaults:
  - kdf_plus
  - _self_

name: kdf_plus_auto_fusion
fusion:
  enabled: true
  alpha: auto

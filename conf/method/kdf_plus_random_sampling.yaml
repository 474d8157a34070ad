# Table V ablation: KDF+ w/o loss-aware sampling (random sampling). Same as method=kdf_plus with one override.
defaults:
  - kdf_plus
  - _self_

name: kdf_plus_random_sampling
sampling: random

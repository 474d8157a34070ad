# Table V ablation: KDF+ w/o equal domain (InCloud's max replacement). Same as method=kdf_plus with one override.
defaults:
  - kdf_plus
  - _self_

name: kdf_plus_max_replacement
memory:
  policy: max_replacement

# Table V ablation: KDF+ w/o experience replay (memory mixed into the current data). Same as method=kdf_plus with one override.
defaults:
  - kdf_plus
  - _self_

name: kdf_plus_mix
replay: mix

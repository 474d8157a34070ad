# Table V ablation: KDF+ w/o rehearsal enhancement. Same as method=kdf_plus with one override.
defaults:
  - kdf_plus
  - _self_

name: kdf_plus_no_rehearsal
rehearsal:
  enabled: false

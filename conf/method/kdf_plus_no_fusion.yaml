# Table V row: KDF+ without knowledge fusion (the KDF+ paper's method section and objective name no
# fusion; its text says KDF+ extends the KDF framework, whose second module fusion is: docs/methods.md).
defaults:
  - kdf_plus
  - _self_

name: kdf_plus_no_fusion
fusion:
  enabled: false

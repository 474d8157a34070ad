# MICL + the KDF+ components (as incloud_plus): loss-aware sampling and rehearsal enhancement on top of
# MICL, everything else as method=micl.
defaults:
  - micl
  - _self_

name: micl_plus
sampling: loss_aware
sampling_floor: 0.01
loss_head:
  hidden: 128
  lr_scale: 0.5
rehearsal:
  enabled: true
  weight: 0.08
  margin: 0.1

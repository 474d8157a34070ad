# InCloud + the KDF+ components (paper Fig. 5): loss-aware sampling and rehearsal enhancement on top
# of InCloud, everything else as method=incloud.
defaults:
  - incloud
  - _self_

name: incloud_plus
sampling: loss_aware
sampling_floor: 0.01
loss_head:
  hidden: 128
  lr_scale: 0.5
rehearsal:
  enabled: true
  weight: 0.08
  margin: 0.1

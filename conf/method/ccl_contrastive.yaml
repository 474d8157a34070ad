# CCL with its MoCo contrastive objective (EMA key encoder, one-slot-per-sample feature bank, K = 1000
# negatives outside the non-negative radius, T = 0.07) taking the batch-hard triplet's place, as in CCL's
# code; everything else as method=ccl. docs/baselines.md.
defaults:
  - ccl
  - _self_

name: ccl_contrastive
# One joint forward pass, as CCL's code: L_con on normalised projections is scale-free, so the BatchNorm shortcut
# that the triplet takes under `ccl` (docs/baselines.md) does not pay here.
memory_forward: joint
distill:
  contrastive:
    enabled: true
    weight: 1.0
    temperature: 0.07
    num_negatives: 1000     # CCL's continual steps (10000 in its initial training)
    momentum: 0.99          # θ_k ← 0.99 θ_k + 0.01 θ_q
    replace_pr: true        # L_con instead of the triplet in the total (the triplet is still logged)

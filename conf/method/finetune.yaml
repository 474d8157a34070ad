# Fine-tuning: the lower bound. No distillation, no memory: the empty composition of parts.
name: finetune
distill: null
sampling: null
replay: none
memory: null
rehearsal: {enabled: false}
fusion: {enabled: false}
loss_head: null
